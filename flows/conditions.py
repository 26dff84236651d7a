"""Stage 2: the repertoire in M sampled conditions (one cached task each), plus held-out ones."""

from __future__ import annotations

import pandas as pd
from prefect import flow

from clusterte.condition_outcomes import sample_conditions
from clusterte.config import ExperimentConfig
from flows.tracking import mlflow_run
from tasks.artifacts import ConditionOutcomes, Repertoire
from tasks.caching import stage_key
from tasks.conditions import collect_condition_outcomes, evaluate_condition


def condition_table_path(cfg: ExperimentConfig, repertoire: Repertoire, spec_json: str):
    """Where the repertoire's outcomes under one condition live (shared with the oracles)."""
    sim = cfg.sim.settings()
    key = stage_key("tasks.conditions", sim, repertoire, spec_json)
    return cfg.stage_dir("conditions", repertoire.repertoire_id) / f"{key}.parquet"


def submit_condition(cfg: ExperimentConfig, repertoire: Repertoire, spec_json: str, dask_address):
    return evaluate_condition.submit(
        spec_json,
        repertoire,
        cfg.sim.settings(),
        condition_table_path(cfg, repertoire, spec_json),
        cfg.workers,
        dask_address,
    )


@flow(name="evaluate-conditions", log_prints=True)
def evaluate_conditions(
    cfg: ExperimentConfig,
    repertoire: Repertoire,
    dask_address: str | None = None,
    parent_run_id: str | None = None,
) -> ConditionOutcomes:
    c = cfg.conditions
    conds = sample_conditions(
        cfg.evaluation_distribution(),
        c.n_conditions,
        c.n_heldout,
        cfg.seed,
        stratified=c.sampling == "stratified",
    )
    with mlflow_run(cfg, "conditions", parent_run_id, sections=("sim", "conditions")) as run:
        futures = [submit_condition(cfg, repertoire, s, dask_address) for s in conds["spec"]]
        parts = [f.result() for f in futures]
        key = stage_key("tasks.conditions", cfg.sim.settings(), repertoire, conds)
        result = collect_condition_outcomes(
            conds, parts, repertoire, cfg.stage_dir("conditions", repertoire.repertoire_id, key)
        )
        stats = pd.read_parquet(result.stats)
        for row in stats.itertuples():
            run.metrics(
                {
                    f"displacement_change.{row.condition_id}": row.mean_displacement_change,
                    f"invalid_fraction.{row.condition_id}": row.invalid_fraction,
                }
            )
        for path in (result.outcomes, result.conditions, result.stats):
            run.artifact(path)
    print(stats.to_string(index=False))
    return result
