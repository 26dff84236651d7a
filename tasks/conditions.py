"""Tasks of the condition-outcome stage: the repertoire under each sampled condition."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
from prefect import get_run_logger, task

from clusterte.condition_outcomes import DIMS, condition_statistics
from clusterte.qd.map_elites import PARAM_COLUMNS
from clusterte.sim.conditions import ConditionSpec
from clusterte.sim.evaluator import evaluate_batch
from clusterte.sim.reset_free import ResetFreeOutcomes, measure_reset_free
from clusterte.sim.world import SimSettings
from tasks.artifacts import ConditionOutcomes, Repertoire
from tasks.caching import STAGE_CACHE
from tasks.common import write_parquet


@task(name="evaluate-condition", cache_policy=STAGE_CACHE, persist_result=True, retries=1)
def evaluate_condition(
    spec_json: str,
    repertoire: Repertoire,
    sim: SimSettings,
    out_path: Path,
    workers: int = 1,
    dask_address: str | None = None,
) -> Path:
    """The whole repertoire under one condition, from a reset: one Parquet file per condition."""
    spec = ConditionSpec.model_validate_json(spec_json)
    rep = repertoire.load()
    get_run_logger().info("condition %s: %d policies", spec.name, len(rep))
    r = evaluate_batch(
        rep[PARAM_COLUMNS].to_numpy(), spec, sim, workers=workers, dask_address=dask_address
    )
    df = pd.DataFrame({"policy_id": np.arange(len(rep), dtype=np.int64)})
    df["dx"], df["dy"], df["dyaw"] = r.outcomes[:, 0], r.outcomes[:, 1], r.outcomes[:, 2]
    df["flipped"], df["body_contact"], df["nonfinite"] = r.flipped, r.body_contact, r.nonfinite
    return write_parquet(df, out_path)


@task(name="reset-free-outcomes", cache_policy=STAGE_CACHE, persist_result=True, retries=1)
def reset_free_outcomes(
    spec_json: str,
    repertoire: Repertoire,
    sim: SimSettings,
    policy_ids: list[int] | None,
    seeds: list[int],
    out_path: Path,
    workers: int = 1,
    dask_address: str | None = None,
) -> Path:
    """Reset-free chains (one per seed) over ``policy_ids`` (None: every policy) in one
    condition: a long table of chain, policy_id, dx, dy, dyaw, flipped."""
    spec = ConditionSpec.model_validate_json(spec_json)
    params = repertoire.load()[PARAM_COLUMNS].to_numpy()
    ids = np.arange(len(params)) if policy_ids is None else np.asarray(policy_ids, np.int64)
    get_run_logger().info(
        "condition %s: %d reset-free chains over %d policies", spec.name, len(seeds), len(ids)
    )
    rf = measure_reset_free(spec_json, sim, params, ids, seeds, workers, dask_address)
    return write_parquet(reset_free_frame(rf), out_path)


def reset_free_frame(rf: ResetFreeOutcomes) -> pd.DataFrame:
    """:class:`ResetFreeOutcomes` as a long table (one row per chain and policy)."""
    S, n = rf.flipped.shape
    df = pd.DataFrame(
        {
            "chain": np.repeat(np.arange(S), n),
            "policy_id": np.tile(rf.policy_ids, S),
            "flipped": rf.flipped.ravel(),
        }
    )
    for d, name in enumerate(DIMS):
        df[name] = rf.outcomes[..., d].ravel()
    return df


def read_reset_free(path: Path) -> ResetFreeOutcomes:
    """The table of :func:`reset_free_outcomes` back as :class:`ResetFreeOutcomes`."""
    df = pd.read_parquet(path).sort_values(["chain", "policy_id"])
    S = int(df["chain"].nunique())
    ids = df.loc[df["chain"] == df["chain"].iloc[0], "policy_id"].to_numpy()
    y = df[list(DIMS)].to_numpy().reshape(S, len(ids), 3)
    return ResetFreeOutcomes(ids, y, df["flipped"].to_numpy().reshape(S, len(ids)))


@task(name="collect-condition-outcomes", cache_policy=STAGE_CACHE, persist_result=True)
def collect_condition_outcomes(
    conditions: pd.DataFrame,
    parts: list[Path],
    repertoire: Repertoire,
    out_dir: Path,
    noise_parts: dict[str, Path] | None = None,
) -> ConditionOutcomes:
    """One long outcome table of every condition, the condition list and their statistics.

    ``noise_parts`` (condition id or ``"intact"`` -> reset-free table) adds ``noise.parquet``:
    per condition the measured noise variance per dim and the reset-free flip rate.
    """
    tables = [pd.read_parquet(p) for p in parts]
    for row, part in zip(conditions.itertuples(), tables, strict=True):
        part.insert(0, "condition_id", row.condition_id)
    result = ConditionOutcomes(Path(out_dir), Path(out_dir).name, repertoire)
    write_parquet(pd.concat(tables, ignore_index=True), result.outcomes)
    write_parquet(conditions, result.conditions)
    intact = repertoire.load()[list(DIMS)].to_numpy()
    write_parquet(condition_statistics(conditions, tables, intact), result.stats)
    if noise_parts:
        rows = []
        for cid, path in noise_parts.items():
            rf = read_reset_free(path)
            var = rf.noise_var()
            rows.append(
                {
                    "condition_id": cid,
                    **{f"noise_var_{d}": float(v) for d, v in zip(DIMS, var, strict=True)},
                    "flip_rate": rf.flip_rate(),
                    "n_policies": len(rf.policy_ids),
                    "n_chains": rf.n_chains,
                }
            )
        write_parquet(pd.DataFrame(rows), result.noise)
    return result
