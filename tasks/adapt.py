"""Tasks shared by the fleet, re-clustering and evaluation stages."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
from prefect import get_run_logger, task
from prefect.cache_policies import INPUTS, TASK_SOURCE

from clusterte.adapt.context import AdaptationContext
from clusterte.basis import Basis
from clusterte.config import load_config
from clusterte.fleet import RobotJob, TaskSettings, run_robots
from tasks.common import write_parquet
from tasks.conditions import PARAMS, outcome_tensor

CACHE = INPUTS - "dask_address" - "config_path" + TASK_SOURCE


@task(name="adaptation-context", cache_policy=CACHE, persist_result=True)
def build_context(
    config_path: str,
    key: str,
    repertoire_path: str,
    outcomes_path: str,
    conditions_path: str,
    basis_path: str,
    out_path: str,
) -> str:
    """Bundle repertoire, simulated-condition outcomes and basis for the agents (one .npz)."""
    cfg = load_config(config_path)
    rep = pd.read_parquet(repertoire_path)
    conds = pd.read_parquet(conditions_path)
    train = conds.loc[conds["split"] == "train", "condition_id"].tolist()
    sim, valid = outcome_tensor(pd.read_parquet(outcomes_path), train, len(rep))
    sim = np.where(valid[..., None], sim, np.nan)
    with np.load(basis_path) as z:
        basis = Basis.from_arrays(z)
    ctx = AdaptationContext(
        params=rep[PARAMS].to_numpy(),
        intact=rep[["dx", "dy", "dyaw"]].to_numpy(),
        sim_outcomes=sim,
        vectors=basis.vectors,
        rte_kernel=cfg.rte.kernel.model_dump(mode="json"),
        cluster_kernel=cfg.clustering.kernel.model_dump(mode="json"),
        features_kind=cfg.clustering.features,
        intact_prior_weight=cfg.evaluation.intact_prior_weight,
    )
    ctx.save(out_path)
    return out_path


def task_settings(cfg) -> TaskSettings:
    a = cfg.arena
    return TaskSettings(
        tuple(a.bounds),
        tuple(tuple(o) for o in a.obstacles),
        a.target_radius,
        a.n_targets,
        a.max_actions_per_target,
        a.target_min_distance,
    )


def mcts_settings(cfg) -> dict:
    return {
        "iterations": cfg.mcts.iterations,
        "max_depth": cfg.mcts.max_depth,
        "c_uct": cfg.mcts.c_uct,
        "gamma": cfg.mcts.gamma,
    }


@task(name="run-robots", cache_policy=CACHE, persist_result=True)
def run_robot_batch(
    config_path: str, key: str, jobs: list[RobotJob], out_path: str, dask_address: str | None = None
) -> str:
    """Run a batch of robot episodes in parallel; one Parquet table of every action."""
    cfg = load_config(config_path)
    logger = get_run_logger()

    def progress(job, steps):
        reached = int(steps["reached"].sum()) if len(steps) else 0
        logger.info(
            "%s (%s): %d actions, %d targets reached", job.robot_id, job.method, len(steps), reached
        )

    frames = run_robots(jobs, workers=cfg.workers, dask_address=dask_address, progress=progress)
    write_parquet(pd.concat(frames, ignore_index=True), out_path)
    return out_path


def outputs_dir(cfg, *parts: str) -> Path:
    return Path(cfg.output_dir).joinpath(*parts)
