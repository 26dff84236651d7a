"""A fleet with a fixed number of robots in each situation (``fleet.robots_per_situation``).

:func:`clusterte.fleet.draw_situations` draws each robot's situation from the world's weights,
so a situation's robot count is multinomial: a world asked for 3 robots per situation gets 2 in
one and 5 in another. A robustness draw (issue #30) sets the count of every situation itself,
to vary fleet density within a world, and needs the fleet to have exactly those counts.

Not imported by any task: a deployment that uses it keys its fleet on this module's code too
(:func:`flows.fleet.fleet_experiment`).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import pandas as pd

from clusterte.seeding import FLEET_SITUATIONS, robot_name
from clusterte.sim.conditions import ConditionDistribution, jitter

__all__ = ["assign_situations", "situation_order"]


def situation_order(
    world: ConditionDistribution, counts: Mapping[str, int], seed: int, stream: int
) -> np.ndarray:
    """Every fleet robot's situation (index of a world entry), in a seeded order.

    Parameters
    ----------
    world : ConditionDistribution
    counts : mapping of situation name -> int
        Robots in each situation (a name left out: none).
    seed, stream : int
        The order is a permutation drawn from ``default_rng([seed, stream])`` (the stratified
        order's generator of :meth:`ConditionDistribution.draw`).

    Returns
    -------
    ndarray of shape (sum(counts),), int
        Entry ``k``: the situation of robot ``k``.

    Raises
    ------
    ValueError
        For a name that is not a situation of ``world`` or a negative count.
    """
    unknown = sorted(set(counts) - set(world.names))
    if unknown:
        raise ValueError(f"situations {unknown} are not in the world ({world.names})")
    if any(int(n) < 0 for n in counts.values()):
        raise ValueError(f"negative robot count in {dict(counts)}")
    per_entry = [int(counts.get(name, 0)) for name in world.names]
    pool = np.repeat(np.arange(len(per_entry)), per_entry)
    return np.random.default_rng([seed, stream]).permutation(pool)


def assign_situations(
    world: ConditionDistribution,
    counts: Mapping[str, int],
    n: int,
    seed: int,
    start: int = 0,
    stream: int = FLEET_SITUATIONS,
) -> pd.DataFrame:
    """Hidden situations of robots ``start .. start+n-1`` of a fleet with exactly ``counts``.

    The whole fleet's order is fixed by ``seed`` (:func:`situation_order`), so the waves of a
    fleet are slices of one assignment; robot ``k``'s jittered spec is drawn from
    ``default_rng([seed, stream, k])``, as :meth:`ConditionDistribution.draw` draws it.

    Parameters
    ----------
    world : ConditionDistribution
    counts : mapping of situation name -> int
        Robots per situation over the whole fleet.
    n, start : int
        The robots wanted; ``start + n`` must not exceed the fleet (``sum(counts)``).
    seed : int
        The deployment seed.
    stream : int, default=FLEET_SITUATIONS

    Returns
    -------
    DataFrame of n rows
        ``robot_id`` (``robot-00000``), ``situation`` (the world entry's name), ``spec`` (the
        jittered condition as JSON): the columns of :func:`clusterte.fleet.draw_situations`.
    """
    order = situation_order(world, counts, seed, stream)
    if start < 0 or start + n > order.size:
        raise ValueError(f"robots {start}..{start + n - 1} outside a fleet of {order.size}")
    rows = []
    for k in range(start, start + n):
        entry = world.conditions[int(order[k])]
        spec = jitter(entry, np.random.default_rng([seed, stream, k]), k)
        rows.append(
            {
                "robot_id": robot_name(k),
                "situation": entry.spec.name,
                "spec": spec.model_dump_json(),
            }
        )
    return pd.DataFrame(rows, columns=["robot_id", "situation", "spec"])
