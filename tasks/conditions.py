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


@task(name="collect-condition-outcomes", cache_policy=STAGE_CACHE, persist_result=True)
def collect_condition_outcomes(
    conditions: pd.DataFrame, parts: list[Path], repertoire: Repertoire, out_dir: Path
) -> ConditionOutcomes:
    """One long outcome table of every condition, the condition list and their statistics."""
    tables = [pd.read_parquet(p) for p in parts]
    for row, part in zip(conditions.itertuples(), tables, strict=True):
        part.insert(0, "condition_id", row.condition_id)
    result = ConditionOutcomes(Path(out_dir), Path(out_dir).name, repertoire)
    write_parquet(pd.concat(tables, ignore_index=True), result.outcomes)
    write_parquet(conditions, result.conditions)
    intact = repertoire.load()[list(DIMS)].to_numpy()
    write_parquet(condition_statistics(conditions, tables, intact), result.stats)
    return result
