"""Condition specs (damage, terrain, payload) and seeded distributions over them.

A :class:`ConditionSpec` is the typed form of the YAML of DESIGN.md §3; every field is optional
and the defaults are the intact robot on flat ground. A :class:`ConditionDistribution` is a
weighted list of specs with per-field jitter, sampled with an explicit seed.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

N_LEGS = 6
LEG_NAMES = ("rear-left", "middle-left", "front-left", "front-right", "middle-right", "rear-right")


class Payload(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    mass: float = Field(0.0, ge=0.0, le=5.0, description="kg")
    offset: tuple[float, float] = (0.0, 0.0)

    @field_validator("offset")
    @classmethod
    def _offset_on_body(cls, v: tuple[float, float]) -> tuple[float, float]:
        if abs(v[0]) > 0.12 or abs(v[1]) > 0.10:
            raise ValueError(
                "payload offset must lie on the 0.24 x 0.20 m body (|x|<=0.12, |y|<=0.10)"
            )
        return v


def _check_leg(leg: int) -> int:
    if not 0 <= leg < N_LEGS:
        raise ValueError(f"leg id {leg} is not a leg: ids are 0..5 ({', '.join(LEG_NAMES)})")
    return leg


class ConditionSpec(BaseModel):
    """One simulated situation of the robot and its ground."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str = "intact"
    missing_legs: tuple[int, ...] = ()
    shortened_legs: dict[int, float] = Field(default_factory=dict)
    blocked_legs: tuple[int, ...] = ()
    passive_legs: tuple[int, ...] = ()
    motor_strength: float = Field(
        1.0, gt=0.0, le=2.0, description="scale of the 30 N m joint torque"
    )
    friction: float = Field(1.0, gt=0.0, le=5.0)
    payload: Payload = Payload()
    slope_deg: float = Field(0.0, ge=-20.0, le=20.0)

    @field_validator("missing_legs", "blocked_legs", "passive_legs")
    @classmethod
    def _legs(cls, v: tuple[int, ...]) -> tuple[int, ...]:
        for leg in v:
            _check_leg(leg)
        if len(set(v)) != len(v):
            raise ValueError("a leg is listed twice")
        return tuple(sorted(v))

    @field_validator("shortened_legs")
    @classmethod
    def _shortened(cls, v: dict[int, float]) -> dict[int, float]:
        for leg, scale in v.items():
            _check_leg(leg)
            if not 0.0 < scale <= 1.0:
                raise ValueError(f"tibia scale of leg {leg} is {scale}: it must be in (0, 1]")
        return dict(sorted(v.items()))

    @model_validator(mode="after")
    def _disjoint(self) -> ConditionSpec:
        missing = set(self.missing_legs)
        for field in ("blocked_legs", "passive_legs"):
            both = missing & set(getattr(self, field))
            if both:
                raise ValueError(f"legs {sorted(both)} are both missing and in {field}")
        if len(missing) >= N_LEGS:
            raise ValueError("at least one leg must remain")
        return self

    def model_key(self) -> tuple:
        """What changes the URDF (so a worker can reuse a loaded model across conditions)."""
        return (
            self.missing_legs,
            tuple(self.shortened_legs.items()),
            self.payload.mass,
            self.payload.offset,
        )

    def content_hash(self) -> str:
        payload = self.model_dump(mode="json", exclude={"name"})
        return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:16]


class Jitter(BaseModel):
    """Standard deviations of Gaussian per-field jitter (clipped to each field's valid range)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    motor_strength: float = Field(0.0, ge=0.0)
    friction: float = Field(0.0, ge=0.0)
    payload_mass: float = Field(0.0, ge=0.0)
    payload_offset: float = Field(0.0, ge=0.0)
    slope_deg: float = Field(0.0, ge=0.0)
    tibia_scale: float = Field(0.0, ge=0.0)


class WeightedCondition(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    spec: ConditionSpec
    weight: float = Field(1.0, gt=0.0)
    jitter: Jitter = Jitter()


class ConditionDistribution(BaseModel):
    """A weighted list of condition specs with per-field jitter."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    conditions: tuple[WeightedCondition, ...] = Field(min_length=1)

    @model_validator(mode="after")
    def _unique_names(self) -> ConditionDistribution:
        names = [c.spec.name for c in self.conditions]
        if len(set(names)) != len(names):
            raise ValueError(f"condition names must be unique, got {names}")
        return self

    @property
    def names(self) -> list[str]:
        return [c.spec.name for c in self.conditions]

    def sample(
        self, n: int, seed: int, stream: int = 0, stratified: bool = False
    ) -> list[tuple[int, ConditionSpec]]:
        """Draw ``n`` jittered specs; returns (index of the source entry, spec) pairs.

        Draw ``k`` depends only on (seed, stream, k), so asking for one more draw keeps the
        first ``n`` unchanged (adding a condition to a config re-evaluates only that one).
        ``stratified`` cycles through the entries in a seeded order (weights ignored), so
        ``n >= len(entries)`` draws cover every entry.
        """
        return [self.draw(seed, stream, k, stratified) for k in range(n)]

    def draw(
        self, seed: int, stream: int, k: int, stratified: bool = False
    ) -> tuple[int, ConditionSpec]:
        """Draw number ``k`` of a stream: (index of the source entry, jittered spec)."""
        rng = np.random.default_rng([seed, stream, k])
        if stratified:
            order = np.random.default_rng([seed, stream]).permutation(len(self.conditions))
            i = int(order[k % len(order)])
        else:
            w = np.array([c.weight for c in self.conditions])
            i = int(rng.choice(len(w), p=w / w.sum()))
        return i, jitter(self.conditions[i], rng, k)


def jitter(entry: WeightedCondition, rng: np.random.Generator, draw: int) -> ConditionSpec:
    """One jittered copy of ``entry.spec``, named ``<name>#<draw>``."""
    s, j = entry.spec, entry.jitter

    def noisy(value: float, sd: float, lo: float, hi: float) -> float:
        return float(np.clip(value + sd * rng.standard_normal(), lo, hi)) if sd > 0 else value

    offset = s.payload.offset
    if j.payload_offset > 0:
        offset = (
            noisy(offset[0], j.payload_offset, -0.12, 0.12),
            noisy(offset[1], j.payload_offset, -0.10, 0.10),
        )
    return ConditionSpec(
        name=f"{s.name}#{draw}",
        missing_legs=s.missing_legs,
        shortened_legs={k: noisy(v, j.tibia_scale, 0.05, 1.0) for k, v in s.shortened_legs.items()},
        blocked_legs=s.blocked_legs,
        passive_legs=s.passive_legs,
        motor_strength=noisy(s.motor_strength, j.motor_strength, 0.005, 2.0),
        friction=noisy(s.friction, j.friction, 0.02, 5.0),
        payload=Payload(mass=noisy(s.payload.mass, j.payload_mass, 0.0, 5.0), offset=offset),
        slope_deg=noisy(s.slope_deg, j.slope_deg, -20.0, 20.0),
    )


class ConfigFileError(ValueError):
    """A YAML file failed validation; the message names the file and the offending keys."""


def format_validation_error(path: Path | str, err: ValidationError) -> str:
    lines = [f"{path}: invalid configuration"]
    for e in err.errors():
        key = ".".join(str(p) for p in e["loc"]) or "<root>"
        lines.append(f"  - {key}: {e['msg']}")
    return "\n".join(lines)


def read_yaml(path: Path | str) -> object:
    path = Path(path)
    if not path.is_file():
        raise ConfigFileError(f"{path}: file not found")
    try:
        return yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise ConfigFileError(f"{path}: not valid YAML: {exc}") from exc


def load_condition(path: Path | str) -> ConditionSpec:
    data = read_yaml(path) or {}
    try:
        return ConditionSpec.model_validate(data)
    except ValidationError as err:
        raise ConfigFileError(format_validation_error(path, err)) from None


def load_condition_list(path: Path | str) -> list[ConditionSpec]:
    """A YAML list of specs (or a mapping with a ``conditions`` list of specs)."""
    data = read_yaml(path)
    if isinstance(data, dict) and "conditions" in data:
        data = data["conditions"]
    if not isinstance(data, list) or not data:
        raise ConfigFileError(f"{path}: expected a non-empty list of condition specs")
    specs = []
    for i, item in enumerate(data):
        try:
            specs.append(ConditionSpec.model_validate(item))
        except ValidationError as err:
            raise ConfigFileError(format_validation_error(f"{path}[{i}]", err)) from None
    return specs


def load_distribution(path: Path | str) -> ConditionDistribution:
    data = read_yaml(path)
    try:
        return ConditionDistribution.model_validate(data)
    except ValidationError as err:
        raise ConfigFileError(format_validation_error(path, err)) from None
