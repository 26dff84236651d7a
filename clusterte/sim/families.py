"""The condition families a deployment is made of, and the simulated library that covers them.

A damage (``missing``, ``blocked``, ``shortened`` on one leg, or ``weak_motors``), an
environment (``ice``, a ``payload``), or a compound of a damage with an environment. The
robustness study draws its fleet worlds from these families
(:func:`clusterte.robustness.draw_world`); :func:`library_distribution` builds the simulated
conditions that cover them (issue #30): each leg damage on each leg, weak motors, each
environment, and each damage kind compounded with each environment, magnitudes drawn from the
families' ranges. Both use :func:`damage` and :func:`environment`, so the library and the
worlds it is tested on are drawn from the same ranges.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from clusterte.seeding import library_rng
from clusterte.sim.conditions import (
    N_LEGS,
    ConditionDistribution,
    ConditionSpec,
    Jitter,
    Payload,
    WeightedCondition,
)

__all__ = [
    "DAMAGES",
    "ENVIRONMENTS",
    "LEG_DAMAGES",
    "damage",
    "environment",
    "library_distribution",
    "library_entries",
]

#: The damage family: what breaks on a leg (``weak_motors``: every motor, no leg).
DAMAGES = ("missing", "blocked", "shortened", "weak_motors")
#: The damages that happen to one leg.
LEG_DAMAGES = ("missing", "blocked", "shortened")
#: The environment families a compound adds to a damage.
ENVIRONMENTS = ("ice", "payload")


def damage(kind: str, leg: int, rng: np.random.Generator) -> tuple[dict, dict, str]:
    """Spec fields, jitter and a name of one damage on ``leg`` (magnitudes drawn from ``rng``:
    a shortened tibia at 0.4-0.7 of its length, weak motors at 0.1-0.4 of their strength)."""
    if kind == "missing":
        return {"missing_legs": (leg,)}, {}, f"missing_{leg}"
    if kind == "blocked":
        return {"blocked_legs": (leg,)}, {}, f"blocked_{leg}"
    if kind == "shortened":
        scale = round(float(rng.uniform(0.4, 0.7)), 2)
        return {"shortened_legs": {leg: scale}}, {"tibia_scale": 0.03}, f"short_{leg}"
    strength = round(float(rng.uniform(0.1, 0.4)), 2)
    return {"motor_strength": strength}, {"motor_strength": 0.02}, "weak_motors"


def environment(kind: str, rng: np.random.Generator) -> tuple[dict, dict, str]:
    """Spec fields, jitter and a name of one environment (ice: friction 0.15-0.4; a payload of
    0.8-2 kg offset up to 8 cm from the centre)."""
    if kind == "ice":
        friction = round(float(rng.uniform(0.15, 0.4)), 2)
        return {"friction": friction}, {"friction": 0.04}, "ice"
    mass = round(float(rng.uniform(0.8, 2.0)), 2)
    offset = tuple(round(float(v), 3) for v in rng.uniform(-0.08, 0.08, size=2))
    return (
        {"payload": Payload(mass=mass, offset=offset)},
        {"payload_mass": 0.2, "payload_offset": 0.01},
        "payload",
    )


def _entry(parts: Sequence[tuple[dict, dict, str]]) -> WeightedCondition:
    fields: dict = {}
    jitter: dict = {}
    for f, j, _ in parts:
        fields.update(f)
        jitter.update(j)
    name = "lib_" + "_".join(n for _, _, n in parts)
    return WeightedCondition(spec=ConditionSpec(name=name, **fields), jitter=Jitter(**jitter))


def library_entries(
    rng: np.random.Generator,
    damages: Sequence[str] = DAMAGES,
    environments: Sequence[str] = ENVIRONMENTS,
    legs: Sequence[int] = tuple(range(N_LEGS)),
    compounds: bool = True,
) -> list[WeightedCondition]:
    """The library's entries, in a fixed order: each leg damage of ``damages`` on each of
    ``legs``, weak motors (if named), each environment, then (``compounds``) each damage kind
    with each environment on a leg drawn from ``legs``. Magnitudes and compound legs come from
    ``rng`` in that order."""
    unknown = sorted(set(damages) - set(DAMAGES)) + sorted(set(environments) - set(ENVIRONMENTS))
    if unknown:
        raise ValueError(
            f"unknown families {unknown}; damages {DAMAGES}, environments {ENVIRONMENTS}"
        )
    if not legs or any(not 0 <= int(leg) < N_LEGS for leg in legs):
        raise ValueError(f"legs {tuple(legs)}: name legs in [0, {N_LEGS})")
    entries = [
        _entry([damage(kind, int(leg), rng)])
        for kind in damages
        if kind in LEG_DAMAGES
        for leg in legs
    ]
    if "weak_motors" in damages:
        entries.append(_entry([damage("weak_motors", 0, rng)]))
    entries += [_entry([environment(kind, rng)]) for kind in environments]
    if compounds:
        for kind in damages:
            for env in environments:
                leg = int(legs[int(rng.integers(len(legs)))])
                entries.append(_entry([damage(kind, leg, rng), environment(env, rng)]))
    if not entries:
        raise ValueError("the library is empty: name at least one damage or environment")
    return entries


def library_distribution(
    seed: int,
    damages: Sequence[str] = DAMAGES,
    environments: Sequence[str] = ENVIRONMENTS,
    legs: Sequence[int] = tuple(range(N_LEGS)),
    compounds: bool = True,
) -> ConditionDistribution:
    """The simulated library as a distribution of equal weights (stratified sampling of
    ``len(entries)`` conditions draws each entry once, jittered); the intact robot is not an
    entry (every simulated prior has it already). Seeded by ``seed`` alone."""
    rng = library_rng(seed)
    return ConditionDistribution(
        conditions=tuple(library_entries(rng, damages, environments, legs, compounds))
    )
