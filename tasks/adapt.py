"""Tasks shared by the fleet and evaluation stages: the adaptation context, robot episodes."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd
from prefect import get_run_logger, task

from clusterte.adapt.context import AdaptationContext
from clusterte.basis import Basis
from clusterte.condition_outcomes import DIMS, outcome_tensor
from clusterte.fleet import RobotJob, run_robots
from clusterte.qd.map_elites import PARAM_COLUMNS
from tasks.artifacts import BasisArtifact, ConditionOutcomes, ContextArtifact, Repertoire
from tasks.caching import STAGE_CACHE
from tasks.common import write_parquet

if TYPE_CHECKING:
    from clusterte.config import KernelConfig


@task(name="adaptation-context", cache_policy=STAGE_CACHE, persist_result=True)
def build_context(
    repertoire: Repertoire,
    conditions: ConditionOutcomes,
    basis: BasisArtifact,
    rte_kernel: KernelConfig,
    cluster_kernel: KernelConfig,
    features: str,
    intact_prior_weight: float,
    odometry_noise: tuple[float, float, float],
    out_path: Path,
) -> ContextArtifact:
    """Bundle repertoire, simulated-condition outcomes, their measured noise, the deployed
    robots' odometry noise and the basis for the agents (one .npz)."""
    rep = repertoire.load()
    conds = pd.read_parquet(conditions.conditions)
    train = conds.loc[conds["split"] == "train", "condition_id"].tolist()
    outcomes = pd.read_parquet(conditions.outcomes)
    # Flips are data: a flipped rollout keeps its measured displacement; only non-finite ones
    # are missing (a zero move for the agents).
    sim, _ = outcome_tensor(outcomes, train, len(rep))
    nonfinite = outcomes.pivot(index="condition_id", columns="policy_id", values="nonfinite")
    sim[nonfinite.loc[train].to_numpy(bool)] = np.nan
    noise = {}
    if conditions.noise.exists():
        table = pd.read_parquet(conditions.noise).set_index("condition_id")
        cols = [f"noise_var_{d}" for d in DIMS]
        noise = {
            "intact_noise": table.loc["intact", cols].to_numpy(float),
            "sim_noise": table.loc[train, cols].to_numpy(float),
        }
    with np.load(basis.path) as z:
        vectors = Basis.from_arrays(z).vectors
    ctx = AdaptationContext(
        params=rep[PARAM_COLUMNS].to_numpy(),
        intact=rep[list(DIMS)].to_numpy(),
        sim_outcomes=sim,
        vectors=vectors,
        rte_kernel=rte_kernel.model_dump(mode="json"),
        cluster_kernel=cluster_kernel.model_dump(mode="json"),
        features_kind=features,
        intact_prior_weight=intact_prior_weight,
        odometry_noise=tuple(float(v) for v in odometry_noise),
        **noise,
    )
    ctx.save(out_path)
    return ContextArtifact(Path(out_path), Path(out_path).parent.name)


@task(name="run-robots", cache_policy=STAGE_CACHE, persist_result=True)
def run_robot_batch(
    jobs: list[RobotJob], out_path: Path, workers: int = 1, dask_address: str | None = None
) -> Path:
    """Run a batch of robot episodes in parallel; one Parquet table of every action."""
    logger = get_run_logger()

    def progress(job, steps):
        reached = int(steps["reached"].sum()) if len(steps) else 0
        logger.info(
            "%s (%s): %d actions, %d targets reached", job.robot_id, job.method, len(steps), reached
        )

    frames = run_robots(jobs, workers=workers, dask_address=dask_address, progress=progress)
    return write_parquet(pd.concat(frames, ignore_index=True), out_path)
