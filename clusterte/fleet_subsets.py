"""The nested fleet subsets of the dose-response (issue #30): the first ``n`` robots of each
situation.

Its own module: :mod:`clusterte.fleet_counts` is hashed into a drawn fleet's key, the
dose-response's model fits (:mod:`tasks.density`) hash this one, and neither reads the report.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

__all__ = ["nested_subset"]


def nested_subset(
    experience_robots: Sequence[tuple[str, str]], situation_of: Mapping[str, str], n: int
) -> list[str]:
    """The experiences of the first ``n`` robots of each situation.

    Parameters
    ----------
    experience_robots : sequence of (experience id, robot id)
        In robot order (the fleet's deployment order).
    situation_of : mapping
        Robot id -> its hidden situation (the ground truth: the experiment's design decides
        the subsets, no method sees it).
    n : int
        Robots per situation, >= 1.

    Returns
    -------
    list of str
        Experience ids, in the given order; level ``n`` holds every experience of level
        ``n - 1`` (nested).
    """
    if n < 1:
        raise ValueError(f"robots per situation must be >= 1; got {n}")
    robots: dict[str, list[str]] = {}
    for _, robot in experience_robots:
        situation = situation_of.get(robot, "unknown")
        kept = robots.setdefault(situation, [])
        if robot not in kept and len(kept) < n:
            kept.append(robot)
    chosen = {r for kept in robots.values() for r in kept}
    return [e for e, robot in experience_robots if robot in chosen]
