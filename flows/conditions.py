"""Stage 2: the repertoire in M sampled conditions (one cached task each), plus held-out ones."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pandas as pd
from prefect import flow
from prefect.futures import PrefectFuture

from clusterte.condition_outcomes import sample_conditions
from clusterte.config import ExperimentConfig
from clusterte.seeding import chain_seeds, noise_policy_rng
from clusterte.sim.conditions import ConditionSpec
from clusterte.sim.reset_free import noise_policies
from clusterte.sim.world import SimSettings
from flows.tracking import mlflow_run
from tasks.artifacts import ConditionOutcomes, Repertoire
from tasks.caching import task_key
from tasks.conditions import collect_condition_outcomes, evaluate_condition, reset_free_outcomes

INTACT = ConditionSpec().model_dump_json()

#: The table rollouts submitted in this process, by output file: a second submit of the same
#: table (the pipeline's early start of the evaluation's oracle tables, then the evaluation)
#: gets the running future instead of rolling the table out twice.
_SUBMITTED: dict[Path, PrefectFuture] = {}


def _submit_once(path: Path, submit: Callable[[], PrefectFuture]) -> PrefectFuture:
    """``submit()``'s future for the table at ``path``, unless one is running or done (a failed,
    crashed or cancelled one is submitted again; a done one's file is the cache's concern)."""
    future = _SUBMITTED.get(path)
    state = future.state if future is not None else None
    if state is None or state.is_failed() or state.is_crashed() or state.is_cancelled():
        future = _SUBMITTED[path] = submit()
    return future


def condition_table_path(
    cfg: ExperimentConfig,
    repertoire: Repertoire,
    spec_json: str,
    settings: SimSettings | None = None,
):
    """Where the repertoire's outcomes under one condition live (shared with the oracles);
    ``settings``: a deployed robot's physics (default: the design simulator's)."""
    sim = settings or cfg.sim.settings()
    key = task_key(evaluate_condition, sim, repertoire, spec_json)
    return cfg.stage_dir("conditions", repertoire.repertoire_id) / f"{key}.parquet"


def submit_condition(
    cfg: ExperimentConfig,
    repertoire: Repertoire,
    spec_json: str,
    dask_address,
    settings: SimSettings | None = None,
):
    path = condition_table_path(cfg, repertoire, spec_json, settings)
    sim = settings or cfg.sim.settings()
    return _submit_once(
        path,
        lambda: evaluate_condition.submit(
            spec_json, repertoire, sim, path, cfg.workers, dask_address
        ),
    )


def submit_reset_free(
    cfg: ExperimentConfig,
    repertoire: Repertoire,
    spec_json: str,
    dask_address,
    all_policies: bool = False,
    n_chains: int | None = None,
    settings: SimSettings | None = None,
):
    """Reset-free chains in one condition: over ``conditions.noise_policies`` policies (the
    noise measurement) or, ``all_policies``, over the whole repertoire (the oracle_rf prior);
    ``settings``: a deployed robot's physics (default: the design simulator's)."""
    c = cfg.conditions
    n_chains = c.noise_chains if n_chains is None else n_chains
    ids = (
        None
        if all_policies
        else noise_policies(
            repertoire.n_policies, c.noise_policies, noise_policy_rng(cfg.seed)
        ).tolist()
    )
    seeds = chain_seeds(cfg.seed, n_chains)
    sim = settings or cfg.sim.settings()
    key = task_key(reset_free_outcomes, sim, repertoire, spec_json, ids, seeds)
    path = cfg.stage_dir("reset_free", repertoire.repertoire_id) / f"{key}.parquet"
    return _submit_once(
        path,
        lambda: reset_free_outcomes.submit(
            spec_json, repertoire, sim, ids, seeds, path, cfg.workers, dask_address
        ),
    )


@flow(name="evaluate-conditions", log_prints=True)
def evaluate_conditions(
    cfg: ExperimentConfig,
    repertoire: Repertoire,
    dask_address: str | None = None,
    parent_run_id: str | None = None,
) -> ConditionOutcomes:
    """Stage 2: roll the whole repertoire out in ``conditions.n_conditions`` sampled simulated
    conditions (and ``n_heldout`` held-out ones) from a reset, and measure the reset-free
    spread of some policies per condition (every prior's noise)."""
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
        noise_futures = {}
        if c.noise_chains:
            train = conds[conds["split"] == "train"]
            measured = [("intact", INTACT), *zip(train["condition_id"], train["spec"], strict=True)]
            noise_futures = {
                cid: submit_reset_free(cfg, repertoire, spec, dask_address)
                for cid, spec in measured
            }
        parts = [f.result() for f in futures]
        noise_parts = {cid: f.result() for cid, f in noise_futures.items()}
        key = task_key(
            collect_condition_outcomes,
            cfg.sim.settings(),
            repertoire,
            conds,
            c.noise_chains,
            c.noise_policies,
            cfg.seed,
        )
        result = collect_condition_outcomes(
            conds,
            parts,
            repertoire,
            cfg.stage_dir("conditions", repertoire.repertoire_id, key),
            noise_parts,
        )
        stats = pd.read_parquet(result.stats)
        if noise_parts:
            noise = pd.read_parquet(result.noise)
            print(noise.to_string(index=False))
            for row in noise.itertuples():
                run.metrics(
                    {
                        f"noise_sd_{d}.{row.condition_id}": getattr(row, f"noise_var_{d}") ** 0.5
                        for d in ("dx", "dy", "dyaw")
                    }
                )
            run.artifact(result.noise)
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
