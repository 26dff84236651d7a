"""A family of deployments (issue #23): drawn fleet worlds, reality gaps and fleet sizes, and
the random-effects pooling of per-draw comparisons.

A *draw* is one deployment: a fleet world of situations composed at random from the damage,
terrain and load families of :class:`~clusterte.sim.conditions.ConditionSpec` (singles and
compounds, with jitter), a systematic reality gap (each factor's offset from the design a drawn
multiple of a reference gap's), and a number of robots per situation. Every draw shares the
design-time stages (repertoire, simulated conditions, basis); each runs its own fleet,
re-clustering and evaluation. Pooling: DerSimonian-Laird random effects over the draws' paired
mean differences (:func:`random_effects`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from scipy import stats

from clusterte.sim.conditions import ConditionDistribution, Jitter, Payload, WeightedCondition
from clusterte.sim.conditions import ConditionSpec as Spec
from clusterte.sim.world import JOINT_DAMPING_LIMIT, SimSettings

__all__ = [
    "stable_gap",
    "DAMAGES",
    "Deployment",
    "DrawRanges",
    "PooledEffect",
    "draw_deployment",
    "draw_reality",
    "draw_world",
    "random_effects",
]

#: The damage family: what breaks on a leg.
DAMAGES = ("missing", "blocked", "shortened", "weak_motors")
#: The environment families a compound adds to a damage.
ENVIRONMENTS = ("ice", "payload")
N_LEGS = 6


@dataclass(frozen=True)
class DrawRanges:
    """What a draw may be (the meta-distribution of deployments).

    Parameters
    ----------
    n_situations : int
        Situations per fleet world, the intact robot included.
    compound_fraction : float
        Probability that a non-intact situation is a damage together with ice or a payload.
    gap_scale : (float, float)
        Range of the draw's gap severity ``g``: every systematic factor's offset from the
        design is ``g * u`` times the reference gap's (``g`` = 1: the reference).
    factor_spread : float
        ``u`` is uniform in ``[1 - factor_spread, 1 + factor_spread]``, one per factor.
    robots_per_situation : tuple of int
        The fleet sizes a draw chooses from (robots per situation).
    """

    n_situations: int = 8
    compound_fraction: float = 0.5
    gap_scale: tuple[float, float] = (0.4, 1.6)
    factor_spread: float = 0.5
    robots_per_situation: tuple[int, ...] = (3, 4, 6, 8)

    def __post_init__(self):
        if self.n_situations < 2:
            raise ValueError("a fleet world needs the intact robot and at least one situation")
        if not 0.0 <= self.compound_fraction <= 1.0:
            raise ValueError(f"compound_fraction {self.compound_fraction} is not in [0, 1]")
        lo, hi = self.gap_scale
        if not 0.0 <= lo <= hi:
            raise ValueError(f"gap_scale {self.gap_scale}: need 0 <= low <= high")
        if not 0.0 <= self.factor_spread < 1.0:
            raise ValueError(f"factor_spread {self.factor_spread} is not in [0, 1)")
        if not self.robots_per_situation or min(self.robots_per_situation) < 1:
            raise ValueError("robots_per_situation needs at least one size >= 1")


@dataclass(frozen=True)
class Deployment:
    """One draw of the meta-distribution.

    Attributes
    ----------
    index : int
    world : ConditionDistribution
        The fleet's hidden situations (equal weights).
    systematic : dict
        The reality gap's systematic factors (``reality.systematic`` of a config).
    gap_scale : float
        Its severity ``g``.
    robots_per_situation : int
    """

    index: int
    world: ConditionDistribution
    systematic: dict[str, float]
    gap_scale: float
    robots_per_situation: int

    @property
    def n_robots(self) -> int:
        return self.robots_per_situation * len(self.world.conditions)

    def to_json(self) -> dict:
        return {
            "index": self.index,
            "situations": [c.spec.name for c in self.world.conditions],
            "world": self.world.model_dump(mode="json", exclude_defaults=True),
            "systematic": dict(self.systematic),
            "gap_scale": self.gap_scale,
            "robots_per_situation": self.robots_per_situation,
            "n_robots": self.n_robots,
        }


def _damage(kind: str, leg: int, rng: np.random.Generator) -> tuple[dict, dict, str]:
    """Spec fields, jitter and a name of one damage on ``leg``."""
    if kind == "missing":
        return {"missing_legs": (leg,)}, {}, f"missing_{leg}"
    if kind == "blocked":
        return {"blocked_legs": (leg,)}, {}, f"blocked_{leg}"
    if kind == "shortened":
        scale = round(float(rng.uniform(0.4, 0.7)), 2)
        return {"shortened_legs": {leg: scale}}, {"tibia_scale": 0.03}, f"short_{leg}"
    strength = round(float(rng.uniform(0.1, 0.4)), 2)
    return {"motor_strength": strength}, {"motor_strength": 0.02}, "weak_motors"


def _environment(kind: str, rng: np.random.Generator) -> tuple[dict, dict, str]:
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


def draw_world(rng: np.random.Generator, ranges: DrawRanges) -> ConditionDistribution:
    """A fleet world: the intact robot and ``n_situations - 1`` distinct drawn situations.

    Each is a single (a damage, or ice, or a payload) or, with probability
    ``compound_fraction``, a damage together with ice or a payload. No slopes (README,
    "Slopes are reported apart").

    Returns
    -------
    ConditionDistribution
        Equal weights; names unique (``s<k>_<what>``).
    """
    entries = [WeightedCondition(spec=Spec(name="intact"))]
    seen: set[str] = set()
    while len(entries) < ranges.n_situations:
        k = len(entries)
        fields: dict = {}
        jitter: dict = {}
        parts: list[str] = []
        compound = rng.uniform() < ranges.compound_fraction
        single = None if compound else rng.integers(len(DAMAGES) + len(ENVIRONMENTS))
        if compound or single < len(DAMAGES):
            kind = DAMAGES[int(rng.integers(len(DAMAGES))) if compound else int(single)]
            f, j, name = _damage(kind, int(rng.integers(N_LEGS)), rng)
            fields.update(f), jitter.update(j), parts.append(name)
        if compound or single >= len(DAMAGES):
            kind = (
                ENVIRONMENTS[int(rng.integers(len(ENVIRONMENTS)))]
                if compound
                else ENVIRONMENTS[int(single) - len(DAMAGES)]
            )
            f, j, name = _environment(kind, rng)
            fields.update(f), jitter.update(j), parts.append(name)
        what = "_".join(parts)
        if what in seen:
            continue  # a second situation of the same kind: draw again
        seen.add(what)
        spec = Spec(name=f"s{k}_{what}", **fields)
        entries.append(WeightedCondition(spec=spec, jitter=Jitter(**jitter)))
    return ConditionDistribution(conditions=tuple(entries))


def draw_reality(
    rng: np.random.Generator, reference: Mapping[str, float], g: float, spread: float
) -> dict[str, float]:
    """Systematic factors ``g * u`` times the reference gap's offset from the design.

    Scale factors (``*_scale``) are offsets from 1; ``contact_stiffness`` (the design's contact
    is rigid) scales as its compliance (``reference / (g u)``, harsher = softer) and keeps the
    reference's ``contact_damping``; the other factors are offsets from 0 (integers rounded).
    ``timestep`` and ``solver_iterations`` are copied.

    Parameters
    ----------
    rng : numpy.random.Generator
        One uniform ``u`` per factor of ``reference``, in its order.
    reference : mapping of factor -> value
        A config's ``reality.systematic``.
    g : float
        Severity (0: no gap, 1: the reference).
    spread : float
        ``u`` uniform in ``[1 - spread, 1 + spread]``.

    Returns
    -------
    dict of factor -> value
        Empty for ``g`` = 0.
    """
    out: dict[str, float] = {}
    for factor, value in reference.items():
        u = float(rng.uniform(1.0 - spread, 1.0 + spread))
        if g == 0:
            continue
        if factor.endswith("_scale"):
            out[factor] = round(1.0 + g * u * (value - 1.0), 4)
        elif factor == "contact_stiffness":
            out[factor] = round(value / (g * u), 1)
        elif factor == "contact_damping":
            out[factor] = float(value)
        elif factor in ("timestep", "solver_iterations"):
            out[factor] = value
        elif factor == "actuation_delay":
            out[factor] = float(round(g * u * value))
        elif factor == "restitution":
            out[factor] = round(min(1.0, g * u * value), 4)
        else:
            out[factor] = round(g * u * value, 6)
    if "contact_stiffness" in out and "contact_damping" not in out:
        out.pop("contact_stiffness")  # both or neither (RealityModel)
    return out


def stable_gap(systematic: Mapping[str, float], design: SimSettings) -> dict[str, float]:
    """``systematic`` with its ``joint_damping`` capped at the simulator's stability bound.

    :class:`~clusterte.sim.world.SimSettings` needs ``joint_damping * timestep <=
    JOINT_DAMPING_LIMIT * mass_scale`` (the deployed robot's timestep and mass scale); a drawn
    severity can ask for more damping than the simulator can integrate. The cap is rounded down
    to the 6 decimals a drawn damping has, so the gap a draw's spec records is the one its
    robots run with.
    """
    out = dict(systematic)
    if "joint_damping" not in out:
        return out
    timestep = float(out.get("timestep", design.timestep))
    mass = design.mass_scale * float(out.get("mass_scale", 1.0))
    damping = min(
        float(out["joint_damping"]), math.floor(JOINT_DAMPING_LIMIT * mass / timestep * 1e6) / 1e6
    )
    while damping * timestep > JOINT_DAMPING_LIMIT * mass:  # the bound, rounded, may sit above
        damping = round(damping - 1e-6, 6)
    out["joint_damping"] = damping
    return out


def draw_deployment(
    seed: int,
    index: int,
    ranges: DrawRanges,
    reference_gap: Mapping[str, float],
    design: SimSettings,
) -> Deployment:
    """Draw ``index`` of the family seeded by ``seed`` (independent of every other draw); its
    gap is capped where the ``design`` simulator is stable (:func:`stable_gap`)."""
    rng = np.random.default_rng([seed, 23, index])
    world = draw_world(rng, ranges)
    lo, hi = ranges.gap_scale
    g = round(float(rng.uniform(lo, hi)), 3)
    systematic = draw_reality(rng, reference_gap, g, ranges.factor_spread)
    systematic = stable_gap(systematic, design)
    rps = int(ranges.robots_per_situation[int(rng.integers(len(ranges.robots_per_situation)))])
    return Deployment(index, world, systematic, g, rps)


@dataclass(frozen=True)
class PooledEffect:
    """A random-effects estimate over draws.

    Attributes
    ----------
    estimate, se : float
        Pooled mean difference and its standard error (Hartung-Knapp, see
        :func:`random_effects`).
    ci : (float, float)
        95 % interval.
    p_value : float
        Two-sided, of estimate = 0.
    tau2 : float
        Between-draw variance (DerSimonian-Laird).
    i2 : float
        Share of the spread due to heterogeneity (0 to 1).
    n_draws : int
    """

    estimate: float
    se: float
    ci: tuple[float, float]
    p_value: float
    tau2: float
    i2: float
    n_draws: int

    def to_json(self) -> dict:
        return {
            "estimate": self.estimate,
            "se": self.se,
            "ci": list(self.ci),
            "p_value": self.p_value,
            "tau2": self.tau2,
            "i2": self.i2,
            "n_draws": self.n_draws,
        }


def random_effects(
    estimates: Sequence[float], variances: Sequence[float], interval: str = "hartung_knapp"
) -> PooledEffect:
    """Random-effects pooling of per-draw estimates: DerSimonian-Laird's between-draw variance,
    and the interval of Hartung and Knapp.

    With a handful of draws the DerSimonian-Laird interval (normal quantile, ``se`` taken as
    known) is too narrow; the Hartung-Knapp interval estimates the spread of the draws around
    the pooled estimate and uses Student's t with ``k - 1`` degrees of freedom. Its standard
    error is never taken below DerSimonian-Laird's (the modification of Röver et al., 2015,
    for draws that agree more than their variances say).

    Parameters
    ----------
    estimates : sequence of k float
        Per-draw mean differences.
    variances : sequence of k float
        Their sampling variances (se**2), > 0.
    interval : {"hartung_knapp", "normal"}, default="hartung_knapp"
        ``"normal"``: DerSimonian-Laird's own interval. One draw always gets it.

    Returns
    -------
    PooledEffect

    Raises
    ------
    ValueError
        With no draw, mismatched lengths or a variance <= 0 or not finite.
    """
    if interval not in ("hartung_knapp", "normal"):
        raise ValueError(f"unknown interval {interval!r}: 'hartung_knapp' or 'normal'")
    y = np.asarray(estimates, float)
    v = np.asarray(variances, float)
    if y.size == 0 or y.shape != v.shape:
        raise ValueError("need one variance per estimate, at least one draw")
    if not np.all(np.isfinite(y)) or not np.all(np.isfinite(v)) or np.any(v <= 0):
        raise ValueError("estimates must be finite and variances finite and > 0")
    w = 1.0 / v
    fixed = float(np.sum(w * y) / np.sum(w))
    q = float(np.sum(w * (y - fixed) ** 2))
    k = y.size
    c = float(np.sum(w) - np.sum(w**2) / np.sum(w))
    tau2 = max(0.0, (q - (k - 1)) / c) if k > 1 and c > 0 else 0.0
    w_star = 1.0 / (v + tau2)
    est = float(np.sum(w_star * y) / np.sum(w_star))
    se = float(math.sqrt(1.0 / np.sum(w_star)))
    i2 = max(0.0, (q - (k - 1)) / q) if q > 0 and k > 1 else 0.0
    if interval == "hartung_knapp" and k > 1:
        spread = float(np.sum(w_star * (y - est) ** 2) / ((k - 1) * np.sum(w_star)))
        se = max(se, math.sqrt(spread))
        quantile = float(stats.t.ppf(0.975, k - 1))
        p = float(2 * stats.t.sf(abs(est / se), k - 1))
    else:
        quantile = float(stats.norm.ppf(0.975))
        p = float(2 * stats.norm.sf(abs(est / se)))
    return PooledEffect(est, se, (est - quantile * se, est + quantile * se), p, tau2, i2, int(k))


def draw_config(
    base: Mapping, deployment: Deployment, name: str, fleet: Mapping, evaluation: Mapping
) -> dict:
    """The experiment config (YAML data) of one draw: ``base`` with the draw's world file
    (``conditions/world.yaml`` beside it), systematic gap and fleet size, and the overrides.

    Parameters
    ----------
    base : mapping
        The base experiment config's data as read from its file.
    deployment : Deployment
    name : str
        The draw's experiment name (its registry, pointer and MLflow experiment).
    fleet, evaluation : mapping
        Keys overriding the base's ``fleet`` / ``evaluation`` sections.

    Returns
    -------
    dict
    """
    data = {k: v for k, v in dict(base).items() if k != "source"}
    data["name"] = name
    reality = dict(data.get("reality") or {})
    reality["systematic"] = dict(deployment.systematic)
    data["reality"] = reality
    data["fleet"] = {
        **dict(data.get("fleet") or {}),
        **dict(fleet),
        "world": "conditions/world.yaml",
        "n_robots": deployment.n_robots,
    }
    data["evaluation"] = {**dict(data.get("evaluation") or {}), **dict(evaluation)}
    return data


def _paired(test: Mapping | None) -> tuple[float, float] | None:
    """(mean difference, its sampling variance) of a paired test, or None."""
    if not test or test.get("mean_difference") is None:
        return None
    n, sd = test.get("n_pairs") or 0, test.get("sd_difference")
    if n < 2 or sd is None or not math.isfinite(sd):
        return None
    return float(test["mean_difference"]), max(float(sd) ** 2 / n, 1e-12)


def pool_draws(
    draws: Sequence[Mapping], pairs: Sequence[tuple[str, str]], test_set: str = "seen"
) -> dict:
    """Per comparison ``a_vs_b``: the random-effects estimate over the draws and the gap closure.

    Parameters
    ----------
    draws : sequence of mapping
        Each draw's evaluation summary (``summary.json``), whose ``primary[test_set]`` holds
        the paired tests of ``pairs`` (actions per target, ``a - b``).
    pairs : sequence of (str, str)
        Must include ``("oracle", "rte")``.
    test_set : str, default="seen"

    Returns
    -------
    dict
        ``{"a_vs_b": {**PooledEffect.to_json(), "per_draw": [estimate or None, ...],
        "gap_closure": pooled (rte - a) / (rte - oracle) for "a_vs_rte", else None}}``.
    """
    out: dict = {}
    for a, b in pairs:
        name = f"{a}_vs_{b}"
        per = [_paired(((d.get("primary") or {}).get(test_set) or {}).get(name)) for d in draws]
        ok = [p for p in per if p is not None]
        entry: dict = {"per_draw": [None if p is None else p[0] for p in per]}
        if ok:
            entry |= random_effects([p[0] for p in ok], [p[1] for p in ok]).to_json()
        out[name] = entry
    control = out.get("oracle_vs_rte", {}).get("estimate")
    for name, entry in out.items():
        a, _, b = name.partition("_vs_")
        closes = b == "rte" and control is not None and control < 0 and "estimate" in entry
        entry["gap_closure"] = entry["estimate"] / control if closes else None
    return out


def gap_closure(methods: Mapping, method: str) -> float | None:
    """``(rte - method) / (rte - oracle)`` from one test set's method means (actions per
    target); None without a positive control (oracle not below rte)."""
    try:
        rte = methods["rte"]["actions_per_target"]
        oracle = methods["oracle"]["actions_per_target"]
        value = methods[method]["actions_per_target"]
    except (KeyError, TypeError):
        return None
    if None in (rte, oracle, value) or rte - oracle <= 0:
        return None
    return (rte - value) / (rte - oracle)
