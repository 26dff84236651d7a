"""Plausibility bounds on uploaded outcomes, derived from the robot's own repertoire."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

DEFAULT_BOUNDS_MULTIPLE = 3.0
"""Default allowance: an uploaded |dx| or |dy| may be this many times the repertoire's reach.

On the runs checked when this was set, valid (not flipped) outcomes of damaged robots in every
evaluation condition and of the fleet stayed within 1.2x (smoke repertoire, K=7) and 1.5x
(quick repertoire, K=230) of the reach, so 3x rejects unit mix-ups (mm for m: 1000x) and broken
odometry without rejecting real data.
"""

YAW_LIMIT = math.pi
"""|dyaw| <= pi: a yaw change is a wrapped angle in radians.

The closed interval [-pi, pi] is accepted because both ends are the same rotation and the
simulator wraps to [-pi, pi).
"""


@dataclass(frozen=True)
class OutcomeBounds:
    """Plausibility bounds on uploaded displacements, derived from a repertoire.

    An uploaded step is physically plausible when ``|dx| <= max_abs_displacement`` and
    ``|dy| <= max_abs_displacement``, with ``max_abs_displacement = multiple * reach``. The
    robot-independent rules (``|dyaw| <= pi``, non-decreasing ``time`` and contiguous steps
    within an experience) apply to every upload, with or without bounds.

    Attributes
    ----------
    repertoire_id : str
        Content hash of the repertoire the bounds come from (the archive's ``repertoire_id``).
    reach : float
        The repertoire's largest simulated displacement in metres: the maximum over its
        policies of ``|dx|`` and ``|dy|`` of their intact (undamaged, flat ground) outcomes.
    multiple : float
        How many times ``reach`` an uploaded ``|dx|`` or ``|dy|`` may be.
    """

    repertoire_id: str
    reach: float
    multiple: float = DEFAULT_BOUNDS_MULTIPLE

    def __post_init__(self) -> None:
        object.__setattr__(self, "repertoire_id", str(self.repertoire_id))
        object.__setattr__(self, "reach", float(self.reach))
        object.__setattr__(self, "multiple", float(self.multiple))
        if not self.repertoire_id:
            raise ValueError("OutcomeBounds needs the repertoire_id the bounds come from")
        if not (math.isfinite(self.reach) and self.reach > 0):
            raise ValueError(f"reach must be a positive number of metres, got {self.reach}")
        if not (math.isfinite(self.multiple) and self.multiple >= 1):
            raise ValueError(f"multiple must be a finite number >= 1, got {self.multiple}")

    @property
    def max_abs_displacement(self) -> float:
        """Largest accepted ``|dx|`` and ``|dy|`` in metres (``multiple * reach``)."""
        return self.multiple * self.reach

    @classmethod
    def from_repertoire(
        cls,
        repertoire: pd.DataFrame,
        repertoire_id: str,
        multiple: float = DEFAULT_BOUNDS_MULTIPLE,
    ) -> OutcomeBounds:
        """Bounds from a repertoire table (``repertoire.parquet`` of the evolve stage).

        Parameters
        ----------
        repertoire : pandas.DataFrame, shape (K, ...)
            One row per policy with the intact outcome columns ``dx`` and ``dy`` (metres);
            policies whose outcome is not finite are ignored.
        repertoire_id : str
            The repertoire's content hash (the archive's ``repertoire_id``).
        multiple : float
            Allowance over the repertoire's reach, default :data:`DEFAULT_BOUNDS_MULTIPLE`.

        Returns
        -------
        OutcomeBounds
        """
        missing = [c for c in ("dx", "dy") if c not in repertoire.columns]
        if missing:
            raise ValueError(
                f"the repertoire table has no column(s) {missing}: pass the evolve stage's "
                f"repertoire.parquet (one row per policy with its intact outcome dx, dy, dyaw)"
            )
        displacement = repertoire[["dx", "dy"]].to_numpy(dtype=np.float64)  # (K, 2)
        finite = np.isfinite(displacement)
        if not finite.any():
            raise ValueError("the repertoire has no finite intact outcome to derive bounds from")
        reach = float(np.max(np.abs(displacement[finite])))
        return cls(repertoire_id=repertoire_id, reach=reach, multiple=multiple)

    def describe(self) -> str:
        """Human-readable bound and where it comes from (used in rejection messages)."""
        return (
            f"|dx|, |dy| <= {self.max_abs_displacement:.6g} m = {self.multiple:g} x "
            f"{self.reach:.6g} m, the largest |dx|, |dy| of the intact simulated outcomes of "
            f"repertoire {self.repertoire_id!r}"
        )

    def to_json(self) -> dict[str, Any]:
        """JSON record for the archive manifest (the derived values are informative only)."""
        return {
            "repertoire_id": self.repertoire_id,
            "reach": self.reach,
            "multiple": self.multiple,
            "max_abs_dx_dy": self.max_abs_displacement,
            "dyaw_range": [-YAW_LIMIT, YAW_LIMIT],
            "derived_from": (
                "reach = max over the repertoire's policies of |dx|, |dy| of their intact "
                "simulated outcomes (metres); an uploaded |dx|, |dy| may be multiple x reach"
            ),
        }

    @classmethod
    def from_json(cls, record: dict[str, Any]) -> OutcomeBounds:
        """Inverse of :meth:`to_json`."""
        return cls(
            repertoire_id=record["repertoire_id"],
            reach=record["reach"],
            multiple=record["multiple"],
        )
