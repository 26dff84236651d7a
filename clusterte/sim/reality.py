"""The reality model: how deployed robots differ from the design-time simulator.

The design simulator (``sim:`` of a config) is what MAP-Elites, the simulated conditions, the
basis and the simulated priors use. A *deployed* robot (every fleet robot, every test robot)
walks in its own physics: the design's, changed by a systematic part shared by every deployed
robot and a per-robot jitter around it, and it measures its outcomes through noisy odometry.

Factors (:data:`FACTORS`; a ``*_scale`` factor multiplies the design's value, the others set
it; see :class:`~clusterte.sim.world.SimSettings` for what each does in the simulator):

========================  =====================================================  ==============
factor                    deployed robot's setting                               valid range
========================  =====================================================  ==============
``timestep``              ``SimSettings.timestep`` (s)                           [1/2000, 1/50]
``solver_iterations``     ``SimSettings.solver_iterations`` (integer)            [1, 500]
``mass_scale``            ``mass_scale`` = design's x value                       [0.1, 10]
``joint_damping``         ``joint_damping`` (N m s/rad)                          [0, stable]
``servo_gain_scale``      ``servo_gain`` = design's x value                       [0.05, 10]
``actuation_delay``       ``actuation_delay`` (integer control updates, 0.01 s)  [0, 100]
``link_friction_scale``   ``link_friction`` = design's x value                    [0.05, 10]
``restitution``           ``restitution``                                        [0, 1]
``contact_stiffness``     ``contact_stiffness`` (N/m; with ``contact_damping``)  [1, inf)
``contact_damping``       ``contact_damping`` (N s/m)                            [0, inf)
========================  =====================================================  ==============

A systematic value outside its range is an error; a jittered draw is clipped to it (and
``joint_damping`` to its stability bound, :func:`~clusterte.sim.world.stable_joint_damping`);
integer factors are rounded. :meth:`RealityModel.none` is the identity: the deployed robot is
the design's and measures exactly.

Shapes: outcomes are ``(dx, dy, dyaw)`` in the robot's frame at the action's start, shape
``(3,)`` or ``(n, 3)``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field

import numpy as np

from clusterte._angles import wrap_angle
from clusterte.sim.world import SimSettings, stable_joint_damping

__all__ = ["FACTORS", "FACTOR_RANGES", "RealityModel"]

#: Every factor a reality model may change, in draw order (one standard normal each).
FACTORS: tuple[str, ...] = (
    "timestep",
    "solver_iterations",
    "mass_scale",
    "joint_damping",
    "servo_gain_scale",
    "actuation_delay",
    "link_friction_scale",
    "restitution",
    "contact_stiffness",
    "contact_damping",
)

#: Valid range of each factor's value (systematic values must lie in it; draws are clipped).
FACTOR_RANGES: dict[str, tuple[float, float]] = {
    "timestep": (1 / 2000, 1 / 50),
    "solver_iterations": (1, 500),
    "mass_scale": (0.1, 10.0),
    "joint_damping": (0.0, math.inf),
    "servo_gain_scale": (0.05, 10.0),
    "actuation_delay": (0, 100),
    "link_friction_scale": (0.05, 10.0),
    "restitution": (0.0, 1.0),
    "contact_stiffness": (1.0, math.inf),
    "contact_damping": (0.0, math.inf),
}

_INTEGER = frozenset({"solver_iterations", "actuation_delay"})
_SCALES = {
    "mass_scale": "mass_scale",
    "servo_gain_scale": "servo_gain",
    "link_friction_scale": "link_friction",
}
_CONTACT = ("contact_stiffness", "contact_damping")


class _FrozenMap(Mapping):
    """A read-only, hashable, picklable ``{factor: value}`` in :data:`FACTORS` order."""

    def __init__(self, data: Mapping[str, float]):
        self._data = {k: data[k] for k in FACTORS if k in data}

    def __getitem__(self, key: str) -> float:
        return self._data[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self._data)

    def __len__(self) -> int:
        return len(self._data)

    def __hash__(self) -> int:
        return hash(tuple(self._data.items()))

    def __repr__(self) -> str:
        return repr(self._data)

    def __reduce__(self):
        return (_FrozenMap, (self._data,))


def _check_names(kind: str, names) -> None:
    unknown = sorted(set(names) - set(FACTORS))
    if unknown:
        raise ValueError(
            f"reality {kind}: unknown factor(s) {unknown}; allowed: {', '.join(FACTORS)}"
        )


@dataclass(frozen=True)
class RealityModel:
    """How every deployed robot's physics and odometry differ from the design simulator.

    Parameters
    ----------
    systematic : mapping of str to float, default={}
        ``factor -> value`` applied to every deployed robot (see :data:`FACTORS`; a
        ``*_scale`` factor multiplies the design's setting). ``contact_stiffness`` and
        ``contact_damping`` go together.
    jitter : mapping of str to float, default={}
        ``factor -> sd`` of a per-robot Gaussian around the systematic value (around the
        design's value, or 1 for a scale, when the factor has no systematic value), clipped to
        the factor's range; integer factors are rounded. A contact factor can be jittered only
        with a systematic value.
    odometry_noise : tuple of 3 float, default=(0, 0, 0)
        Standard deviations (m, m, rad) of the zero-mean Gaussian noise added to each measured
        outcome ``(dx, dy, dyaw)``.
    """

    systematic: Mapping[str, float] = field(default_factory=dict)
    jitter: Mapping[str, float] = field(default_factory=dict)
    odometry_noise: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        _check_names("systematic", self.systematic)
        _check_names("jitter", self.jitter)
        systematic = {}
        for name, value in self.systematic.items():
            v = float(value)
            lo, hi = FACTOR_RANGES[name]
            if not (math.isfinite(v) and lo <= v <= hi):
                raise ValueError(f"reality systematic {name} = {value} is outside [{lo}, {hi}]")
            if name in _INTEGER:
                if v != round(v):
                    raise ValueError(f"reality systematic {name} must be an integer, got {value}")
                v = int(round(v))
            systematic[name] = v
        if (_CONTACT[0] in systematic) != (_CONTACT[1] in systematic):
            raise ValueError(
                "reality systematic: contact_stiffness and contact_damping go together "
                "(give both or neither)"
            )
        jitter = {}
        for name, sd in self.jitter.items():
            s = float(sd)
            if not (math.isfinite(s) and s >= 0):
                raise ValueError(f"reality jitter {name}: sd must be finite and >= 0, got {sd}")
            if name in _CONTACT and s > 0 and name not in systematic:
                raise ValueError(
                    f"reality jitter {name} needs a systematic {name} (and its partner) to "
                    "jitter around: the design's contacts are rigid"
                )
            jitter[name] = s
        noise = tuple(float(v) for v in self.odometry_noise)
        if len(noise) != 3 or not all(math.isfinite(v) and v >= 0 for v in noise):
            raise ValueError(
                "reality odometry_noise must be 3 finite sds >= 0 (dx m, dy m, dyaw rad), got "
                f"{self.odometry_noise}"
            )
        object.__setattr__(self, "systematic", _FrozenMap(systematic))
        object.__setattr__(self, "jitter", _FrozenMap(jitter))
        object.__setattr__(self, "odometry_noise", noise)

    # --- construction ------------------------------------------------------------------------
    @classmethod
    def none(cls) -> RealityModel:
        """The identity: deployed robots are the design's and measure exactly."""
        return cls()

    # --- description -------------------------------------------------------------------------
    @property
    def is_identity(self) -> bool:
        """True when no factor is set or jittered and the odometry is exact."""
        return (
            not self.systematic and not any(self.jitter.values()) and not any(self.odometry_noise)
        )

    def factors(self) -> tuple[str, ...]:
        """The factors this model changes (set or jittered with sd > 0), in :data:`FACTORS`
        order; ``()`` for the identity. Every allowed factor: :data:`FACTORS`."""
        return tuple(f for f in FACTORS if f in self.systematic or self.jitter.get(f, 0.0) > 0)

    def as_dict(self) -> dict:
        """``{"systematic": {...}, "jitter": {...}, "odometry_noise": [...]}`` (JSON-able; the
        keys of the ``reality:`` config section)."""
        return {
            "systematic": dict(self.systematic),
            "jitter": {k: v for k, v in self.jitter.items() if v > 0},
            "odometry_noise": list(self.odometry_noise),
        }

    # --- a deployed robot --------------------------------------------------------------------
    def robot_settings(self, design: SimSettings, rng: np.random.Generator) -> SimSettings:
        """The physics of one deployed robot.

        Parameters
        ----------
        design : SimSettings
            The design simulator's settings.
        rng : numpy.random.Generator
            The robot's generator (``clusterte.seeding.reality_rng``). Draws
            ``len(FACTORS)`` standard normals when any jitter sd is positive, nothing
            otherwise, so a factor's draw does not depend on which others are jittered.

        Returns
        -------
        SimSettings
            ``design`` itself when the model changes no factor.
        """
        if not self.factors():
            return design
        jittered = any(self.jitter.values())
        z = rng.standard_normal(len(FACTORS)) if jittered else np.zeros(len(FACTORS))
        values: dict[str, float] = {}
        for i, name in enumerate(FACTORS):
            sd = self.jitter.get(name, 0.0)
            if name in self.systematic:
                centre = float(self.systematic[name])
            elif sd > 0:
                centre = _design_value(design, name)
            else:
                continue
            v = centre + sd * z[i]
            if sd > 0:
                lo, hi = FACTOR_RANGES[name]
                v = min(max(v, lo), hi)
            values[name] = int(round(v)) if name in _INTEGER else float(v)
        fields: dict = {}
        for name, v in values.items():
            if name in _SCALES:
                target = _SCALES[name]
                fields[target] = float(getattr(design, target) * v)
            else:
                fields[name] = v
        if "joint_damping" in fields and jittered:  # a draw may cross the stability bound
            timestep = fields.get("timestep", design.timestep)
            mass = fields.get("mass_scale", design.mass_scale)
            fields["joint_damping"] = stable_joint_damping(fields["joint_damping"], timestep, mass)
        return dataclasses.replace(design, **fields)

    def measure(self, outcome: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """What a deployed robot's odometry reports for a true outcome.

        Parameters
        ----------
        outcome : array of shape (3,) or (n, 3)
            True ``(dx, dy, dyaw)``.
        rng : numpy.random.Generator
            Draws ``outcome.size`` normals when any odometry sd is positive, nothing otherwise.

        Returns
        -------
        ndarray of the shape of ``outcome``
            ``outcome + noise`` (dyaw wrapped to ``[-pi, pi)``); a copy of ``outcome`` when the
            odometry is exact. Non-finite entries stay non-finite.
        """
        y = np.array(outcome, dtype=float)
        if y.ndim not in (1, 2) or y.shape[-1] != 3:
            raise ValueError(f"outcome must have shape (3,) or (n, 3), got {y.shape}")
        if not any(self.odometry_noise):
            return y
        y = y + rng.normal(0.0, 1.0, size=y.shape) * np.asarray(self.odometry_noise)
        y[..., 2] = wrap_angle(y[..., 2])
        return y


def _design_value(design: SimSettings, name: str) -> float:
    """The design's value of a factor (1 for a scale)."""
    if name in _SCALES:
        return 1.0
    return float(getattr(design, name))
