"""Simulated fleet deployment: robots in hidden situations run the arena task and upload.

A robot job is a plain picklable record; :func:`run_robot` executes it in any process (a local
pool or a Dask worker), loading the shared adaptation context once per process.
"""

from __future__ import annotations

import concurrent.futures as cf
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
import pandas as pd

from clusterte.adapt.context import AdaptationContext, FleetKernels, OraclePrior
from clusterte.adapt.episode import (
    ArenaTask,
    ProbeSet,
    arena_walls,
    run_episode,
    sample_targets,
)
from clusterte.adapt.mcts import Arena, MCTSConfig
from clusterte.methods import FleetPrior, method_spec
from clusterte.priors import ClusterModel
from clusterte.seeding import (
    FLEET_ROBOT,
    FLEET_SITUATIONS,
    episode_rng,
    fleet_robot_seed,
    probe_rng,
    reality_rng,
    robot_index,
    robot_name,
    targets_rng,
)
from clusterte.sim.conditions import ConditionDistribution, ConditionSpec
from clusterte.sim.reality import RealityModel
from clusterte.sim.world import HexapodWorld, SimSettings


@dataclass(frozen=True)
class TaskSettings:
    bounds: tuple[float, float, float, float]
    obstacles: tuple[tuple[float, float, float, float], ...]
    target_radius: float
    n_targets: int
    max_actions_per_target: int
    target_min_distance: float

    def arena(self) -> Arena:
        return Arena(*self.bounds, obstacles=self.obstacles, target_radius=self.target_radius)

    @classmethod
    def from_config(cls, arena) -> TaskSettings:
        """From an ``ArenaConfig`` (the ``arena:`` section of an experiment config)."""
        return cls(
            tuple(arena.bounds),
            tuple(tuple(o) for o in arena.obstacles),
            arena.target_radius,
            arena.n_targets,
            arena.max_actions_per_target,
            arena.target_min_distance,
        )


@dataclass(frozen=True)
class RobotJob:
    robot_id: str
    experience_id: str
    spec_json: str
    seed: int
    method: str
    context_path: str
    settings: SimSettings
    task: TaskSettings
    mcts: dict = field(default_factory=dict)
    # The cluster model (fleet methods and model baselines) or FleetKernels JSON (rte_fleet,
    # sim_mixture_fleet) the agent adapts with.
    model_dir: str | None = None
    oracle_path: str | None = None  # .npz of an OraclePrior (the test condition's outcomes)
    tags: tuple[tuple[str, str], ...] = ()
    replicate: int = 0  # planner seed index: same condition and targets, another planner draw
    # How this deployed robot differs from the design simulator (`settings`): drawn from
    # reality_rng(reality_seed, seed), see robot_reality. None: the design simulator itself.
    reality: RealityModel | None = None
    reality_seed: int = 0
    # Test cases: the test robot's oracle table (.npz of an OraclePrior) and how many of its
    # policies form the case's probe set (run_episode's probe_error). 0: no probe.
    probe_path: str | None = None
    probe_policies: int = 0


def robot_reality(
    reality: RealityModel | None, design: SimSettings, seed: int, robot_key: int
) -> tuple[SimSettings, np.random.Generator]:
    """A deployed robot's physics and the generator its odometry then draws from.

    Parameters
    ----------
    reality : RealityModel or None
        None: the design simulator (``design`` is returned).
    design : SimSettings
    seed : int
        The experiment seed.
    robot_key : int
        The robot's job seed (a fleet robot's, or a test case's: every method of a case, and
        every planner replicate, meets the same robot).

    Returns
    -------
    settings : SimSettings
    rng : numpy.random.Generator
        :func:`clusterte.seeding.reality_rng` after the physics draws.
    """
    rng = reality_rng(seed, robot_key)
    if reality is None:
        return design, rng
    return reality.robot_settings(design, rng), rng


@lru_cache(maxsize=4)
def _context(path: str) -> AdaptationContext:
    return AdaptationContext.load(path)


@lru_cache(maxsize=8)
def _model(path: str) -> ClusterModel:
    return ClusterModel.load(path)


def robot_probe(job: RobotJob, ctx: AdaptationContext) -> ProbeSet | None:
    """The job's probe set: ``probe_policies`` distinct policies drawn from the case's seed
    (:func:`clusterte.seeding.probe_rng`), scored against its oracle table; None without one."""
    if not job.probe_path or job.probe_policies <= 0:
        return None
    n = min(job.probe_policies, ctx.K)
    ids = np.sort(probe_rng(job.seed).choice(ctx.K, size=n, replace=False))
    reference = ctx.filled(OraclePrior.load(job.probe_path).outcomes)[ids]
    return ProbeSet(ids, reference)


def robot_task(job: RobotJob) -> ArenaTask:
    arena = job.task.arena()
    rng = targets_rng(job.seed)
    targets = sample_targets(arena, job.task.n_targets, job.task.target_min_distance, rng)
    return ArenaTask(arena, targets, job.task.max_actions_per_target)


def robot_agent(job: RobotJob):
    """The agent of ``job``'s method (its cluster model, fleet kernels or oracle table)."""
    ctx = _context(job.context_path)
    model, kernels = None, None
    if job.model_dir and method_spec(job.method).fleet_prior is FleetPrior.KERNELS:
        kernels = FleetKernels.load(job.model_dir)
    elif job.model_dir:
        model = _model(job.model_dir)
    oracle = OraclePrior.load(job.oracle_path) if job.oracle_path else None
    return ctx.make_agent(job.method, model, oracle, kernels)


@contextmanager
def deployed_robot(job: RobotJob) -> Iterator[tuple[HexapodWorld, ArenaTask, Callable | None]]:
    """The job's robot in its world: its physics, task and odometry (``measure``, None: exact)."""
    task = robot_task(job)
    settings, odometry_rng = robot_reality(job.reality, job.settings, job.reality_seed, job.seed)
    measure = None
    if job.reality is not None and any(job.reality.odometry_noise):
        reality = job.reality

        def measure(outcome: np.ndarray) -> np.ndarray:
            return reality.measure(outcome, odometry_rng)

    with HexapodWorld(
        ConditionSpec.model_validate_json(job.spec_json), settings, arena_walls(task.arena)
    ) as world:
        yield world, task, measure


def run_robot(job: RobotJob) -> pd.DataFrame:
    """One robot's episode; the rows carry the job's ids and tags."""
    ctx = _context(job.context_path)
    agent = robot_agent(job)
    with deployed_robot(job) as (world, task, measure):
        steps = run_episode(
            world,
            ctx.params,
            agent,
            task,
            MCTSConfig(**job.mcts),
            episode_rng(job.seed, job.replicate),
            measure=measure,
            probe=robot_probe(job, ctx),
        )
    return tag_steps(steps, job)


def tag_steps(steps: pd.DataFrame, job: RobotJob) -> pd.DataFrame:
    """``steps`` with the job's ids in front and its tags at the end."""
    steps.insert(0, "method", job.method)
    steps.insert(0, "experience_id", job.experience_id)
    steps.insert(0, "robot_id", job.robot_id)
    for k, v in job.tags:
        steps[k] = v
    return steps


def run_robots(
    jobs: list[RobotJob],
    workers: int = 1,
    dask_address: str | None = None,
    progress: Callable[[RobotJob, pd.DataFrame], None] | None = None,
) -> list[pd.DataFrame]:
    """Run jobs in parallel; results in job order (each job is deterministic given its seed)."""
    if dask_address is not None:
        from distributed import Client

        client = Client(dask_address, set_as_default=False)
        try:
            results = client.gather([client.submit(run_robot, j, pure=False) for j in jobs])
        finally:
            client.close()
        if progress:
            for j, r in zip(jobs, results, strict=True):
                progress(j, r)
        return results
    if workers <= 1:
        out = []
        for j in jobs:
            out.append(run_robot(j))
            if progress:
                progress(j, out[-1])
        return out
    from clusterte.sim.evaluator import process_pool

    pool = process_pool(workers)
    futures = {pool.submit(run_robot, j): i for i, j in enumerate(jobs)}
    results: list[pd.DataFrame | None] = [None] * len(jobs)
    for fut in cf.as_completed(futures):
        i = futures[fut]
        results[i] = fut.result()
        if progress:
            progress(jobs[i], results[i])
    return [r for r in results if r is not None]


def draw_situations(
    world: ConditionDistribution,
    n: int,
    seed: int,
    start: int = 0,
    stream: int = FLEET_SITUATIONS,
    prefix: str = FLEET_ROBOT,
) -> pd.DataFrame:
    """Hidden situations of robots ``start .. start+n-1`` (ground truth: evaluation only).

    Returns
    -------
    One row per robot: robot_id (``robot-00000``: :func:`clusterte.seeding.robot_name` with
    ``prefix``), situation (the world entry's name), spec (the jittered condition as JSON).
    """
    rows = []
    for k in range(start, start + n):
        src, spec = world.draw(seed, stream, k)
        rows.append(
            {
                "robot_id": robot_name(k, prefix),
                "situation": world.names[src],
                "spec": spec.model_dump_json(),
            }
        )
    return pd.DataFrame(rows)


def fleet_jobs(
    situations: pd.DataFrame,
    method: str,
    context_path: str,
    settings: SimSettings,
    task: TaskSettings,
    mcts: dict,
    seed: int,
    wave_tag: str,
    model_dir: str | None = None,
    reality: RealityModel | None = None,
) -> list[RobotJob]:
    """One job per fleet robot of ``situations`` (see :func:`draw_situations`).

    A robot's experience id is ``<robot_id>-ep<wave_tag>``: unique per deployment wave, so a
    later wave of the same robots adds new experiences instead of colliding with old ones.
    ``reality`` (None: the design simulator) makes each robot's physics and odometry, keyed by
    its seed.
    """
    return [
        RobotJob(
            r.robot_id,
            f"{r.robot_id}-ep{wave_tag}",
            r.spec,
            fleet_robot_seed(seed, robot_index(r.robot_id)),
            method,
            context_path,
            settings,
            task,
            mcts,
            model_dir,
            reality=reality,
            reality_seed=seed,
        )
        for r in situations.itertuples()
    ]
