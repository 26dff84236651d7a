"""One robot's adaptation episode as the clustering sees it, and the coercion of inputs."""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["D_OUT", "Experience", "as_experiences"]

#: Output dimensions of an outcome: (dx, dy, dyaw).
D_OUT = 3


@dataclass(frozen=True, eq=False)
class Experience:
    """One robot's adaptation episode.

    Parameters
    ----------
    id : str
        Unique experience id.
    policy_ids : int array-like of shape (n,)
        Executed repertoire policies, in step order (stored as int64).
    outcomes : float array-like of shape (n, 3)
        Observed (dx, dy, dyaw) of each step; must be finite.

    Raises
    ------
    ValueError
        If ``outcomes`` does not have shape (n, 3) or holds non-finite values.
    """

    id: str
    policy_ids: np.ndarray
    outcomes: np.ndarray

    def __post_init__(self) -> None:
        p = np.asarray(self.policy_ids, dtype=np.int64).reshape(-1)
        y = np.asarray(self.outcomes, dtype=float)
        if y.ndim != 2 or y.shape != (p.shape[0], D_OUT):
            raise ValueError(
                f"experience {self.id!r}: outcomes must have shape ({p.shape[0]}, {D_OUT}); "
                f"got {y.shape}"
            )
        if not np.all(np.isfinite(y)):
            raise ValueError(f"experience {self.id!r}: outcomes contain non-finite values")
        object.__setattr__(self, "id", str(self.id))
        object.__setattr__(self, "policy_ids", p)
        object.__setattr__(self, "outcomes", y)

    @property
    def n(self) -> int:
        """Number of observations ``n``."""
        return int(self.policy_ids.shape[0])


def _get(item: Any, names: Sequence[str]) -> Any:
    for name in names:
        if isinstance(item, Mapping) and name in item:
            return item[name]
        if hasattr(item, name):
            return getattr(item, name)
    return None


def as_experiences(items: Iterable[Any]) -> list[Experience]:
    """Coerce experiences given in any of the accepted forms to :class:`Experience`.

    Parameters
    ----------
    items : iterable of length E
        Each item is an :class:`Experience`, an object or mapping with ``policy_ids`` (n,)
        and ``outcomes`` (n, 3) (and ``experience_id``, ``id`` or ``exp_id``), an ``(id,
        policy_ids, outcomes)`` triple or a ``(policy_ids, outcomes)`` pair (id = position).

    Returns
    -------
    list of E Experience

    Raises
    ------
    TypeError
        If an item has no ``policy_ids`` / ``outcomes``.
    ValueError
        If two experiences share an id.
    """
    out: list[Experience] = []
    for pos, item in enumerate(items):
        if isinstance(item, Experience):
            exp = item
        elif isinstance(item, tuple | list) and len(item) in (2, 3):
            eid = item[0] if len(item) == 3 else pos
            exp = Experience(str(eid), item[-2], item[-1])
        else:
            p, y = _get(item, ("policy_ids",)), _get(item, ("outcomes",))
            if p is None or y is None:
                raise TypeError(f"experience {pos}: need policy_ids and outcomes; got {item!r}")
            eid = _get(item, ("experience_id", "id", "exp_id"))
            exp = Experience(str(pos if eid is None else eid), p, y)
        out.append(exp)
    ids = [e.id for e in out]
    if len(set(ids)) != len(ids):
        dup = sorted({i for i in ids if ids.count(i) > 1})[:5]
        raise ValueError(f"duplicate experience ids: {dup}")
    return out
