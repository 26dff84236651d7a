"""The repertoire's outcomes across simulated conditions: which conditions, tensors, statistics.

Outcome tables are long: one row per (condition, policy) with dx, dy, dyaw and the invalid
flags (flipped, body_contact, nonfinite) of that rollout.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from clusterte.seeding import HELDOUT_CONDITIONS, TRAIN_CONDITIONS
from clusterte.sim.conditions import ConditionDistribution

#: The outcome columns of every outcome table, in order.
DIMS = ("dx", "dy", "dyaw")


def sample_conditions(
    distribution: ConditionDistribution,
    n_train: int,
    n_heldout: int,
    seed: int,
    stratified: bool = True,
) -> pd.DataFrame:
    """Train and held-out draws of the design-time condition distribution.

    Returns
    -------
    One row per condition: condition_id (``train-000``, ``heldout-000``), split, source (the
    distribution entry's name), name, spec (JSON).
    """
    rows = []
    for split, stream, n in (
        ("train", TRAIN_CONDITIONS, n_train),
        ("heldout", HELDOUT_CONDITIONS, n_heldout),
    ):
        for k, (src, spec) in enumerate(
            distribution.sample(n, seed, stream, stratified=stratified)
        ):
            rows.append(
                {
                    "condition_id": f"{split}-{k:03d}",
                    "split": split,
                    "source": distribution.names[src],
                    "name": spec.name,
                    "spec": spec.model_dump_json(),
                }
            )
    return pd.DataFrame(rows)


def invalid_mask(table: pd.DataFrame) -> np.ndarray:
    """(n,) bool: rollouts that flipped or went non-finite."""
    return (table["flipped"] | table["nonfinite"]).to_numpy()


def outcome_tensor(
    table: pd.DataFrame, condition_ids: list[str], n_policies: int
) -> tuple[np.ndarray, np.ndarray]:
    """Long table -> outcomes (M, K, 3) and valid (M, K), in ``condition_ids`` order."""
    out = np.full((len(condition_ids), n_policies, 3), np.nan)
    valid = np.zeros((len(condition_ids), n_policies), bool)
    for m, cid in enumerate(condition_ids):
        part = table[table["condition_id"] == cid].sort_values("policy_id")
        out[m, part["policy_id"]] = part[list(DIMS)].to_numpy()
        valid[m, part["policy_id"]] = ~invalid_mask(part)
    return out, valid


def outcome_array(table: pd.DataFrame) -> np.ndarray:
    """One condition's table -> (K, 3) outcomes in policy order, invalid rollouts NaN."""
    table = table.sort_values("policy_id")
    out = table[list(DIMS)].to_numpy(copy=True)
    out[invalid_mask(table)] = np.nan
    return out


def condition_statistics(
    conditions: pd.DataFrame, parts: list[pd.DataFrame], intact: np.ndarray
) -> pd.DataFrame:
    """How far each condition moves the repertoire.

    Parameters
    ----------
    conditions : rows of :func:`sample_conditions`.
    parts : one outcome table per condition (K rows each, policy order), same order.
    intact : (K, 3) intact outcomes.

    Returns
    -------
    condition_id, name, split, mean_shift (RMS of the (dx, dy) shift over valid rollouts, m),
    mean_displacement_change (mean |(dx, dy)| change, m), invalid_fraction.
    """
    stats = []
    for row, part in zip(conditions.itertuples(), parts, strict=True):
        ok = ~invalid_mask(part)
        xy = part[["dx", "dy"]].to_numpy()
        shift = (xy - intact[:, :2])[ok]
        dist_change = float(
            ((xy[ok] ** 2).sum(1) ** 0.5).mean() - ((intact[ok, :2] ** 2).sum(1) ** 0.5).mean()
        )
        stats.append(
            {
                "condition_id": row.condition_id,
                "name": row.name,
                "split": row.split,
                "mean_shift": float((shift**2).sum(1).mean() ** 0.5),
                "mean_displacement_change": dist_change,
                "invalid_fraction": float(1 - ok.mean()),
            }
        )
    return pd.DataFrame(stats)
