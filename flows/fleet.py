"""Stage 4: the simulated fleet adapts in hidden situations and uploads to the archive."""

from __future__ import annotations

import math
from pathlib import Path

import pandas as pd
from prefect import flow

from clusterte import report
from clusterte.archive import ExperienceArchive, OutcomeBounds, upload_fleet_steps
from clusterte.config import AUTO_AGENT, ExperimentConfig
from clusterte.fleet import TaskSettings, draw_situations, fleet_jobs
from clusterte.fleet_counts import assign_situations
from clusterte.methods import HEADLINE, REFERENCE, method_spec
from flows.tracking import mlflow_run
from tasks.adapt import build_context, run_robot_batch
from tasks.artifacts import (
    BasisArtifact,
    ClusterArtifact,
    ConditionOutcomes,
    ContextArtifact,
    FleetArtifact,
    Repertoire,
)
from tasks.caching import code_hash, content_key, task_key
from tasks.common import save_figure, write_parquet

#: Each wave's per-robot metrics (report.robot_metrics), beside its steps.
ROBOTS_FILE = "robots.parquet"


def adaptation_context(
    cfg: ExperimentConfig,
    repertoire: Repertoire,
    conditions: ConditionOutcomes,
    basis: BasisArtifact,
) -> ContextArtifact:
    """The agents' shared bundle: repertoire, simulated outcomes, basis, kernels, odometry."""
    inputs = (
        repertoire,
        conditions,
        basis,
        cfg.rte.kernel,
        cfg.clustering.kernel,
        cfg.clustering.features,
        cfg.evaluation.intact_prior_weight,
        cfg.reality.odometry_noise,
    )
    out = cfg.stage_dir("context", task_key(build_context, *inputs)) / "context.npz"
    return build_context(*inputs, out)


def fleet_experiment(cfg: ExperimentConfig) -> str:
    """The hash naming one fleet experiment (its archive): the config sections that decide its
    robots, and, with ``fleet.robots_per_situation``, the code that assigns their situations
    (:mod:`clusterte.fleet_counts` is in no task's code)."""
    experiment = cfg.section_hash(
        "seed", "deployment_seed", "sim", "reality", "arena", "mcts", "fleet"
    )
    if cfg.fleet.robots_per_situation is None:
        return experiment
    return content_key(experiment, code_hash(assign_situations.__module__))


def fleet_situations(cfg: ExperimentConfig, n: int) -> pd.DataFrame:
    """The hidden situations of the fleet's first ``n`` robots (ground truth, scoring only):
    drawn from the world's weights, or exactly ``fleet.robots_per_situation`` over the whole
    fleet; seeded by the deployment seed.

    Returns
    -------
    DataFrame of n rows: robot_id, situation, spec (:func:`clusterte.fleet.draw_situations`).
    """
    world, seed = cfg.world_distribution(), cfg.deployment_stage_seed
    counts = cfg.fleet.robots_per_situation
    if counts is None:
        return draw_situations(world, n, seed)
    return assign_situations(world, counts, n, seed)


def wave_actions_per_target(fleet: FleetArtifact) -> float:
    """The mean actions per target of the robots of one deployment wave."""
    return float(pd.read_parquet(fleet.steps.parent / ROBOTS_FILE)["actions_per_target"].mean())


def wave_curve(waves: list[FleetArtifact], out: Path) -> Path:
    """Plot (and table, ``.parquet`` beside it) every wave's robots: the curve over time."""
    robots = pd.concat(
        [pd.read_parquet(f.steps.parent / ROBOTS_FILE).assign(wave=w) for w, f in enumerate(waves)],
        ignore_index=True,
    )
    write_parquet(robots, out.with_suffix(".parquet"))
    return save_figure(report.plot_wave_curve(robots), out)


@flow(name="deploy-fleet", log_prints=True)
def deploy_fleet(
    cfg: ExperimentConfig,
    repertoire: Repertoire,
    conditions: ConditionOutcomes,
    basis: BasisArtifact,
    model: ClusterArtifact | None = None,
    dask_address: str | None = None,
    parent_run_id: str | None = None,
    wave: int = 0,
    previous: FleetArtifact | None = None,
) -> FleetArtifact:
    """Deploy wave ``wave`` of the fleet (``fleet.n_robots`` over ``fleet.waves`` waves).

    Wave 0 adapts with ``fleet.agent``; a later wave with ``fleet.wave_agent`` on ``model``,
    the model re-clustered after ``previous`` (the wave before). Every wave adds to the one
    archive of the fleet experiment; the artifact names the experiences of this wave and the
    waves before (what the next re-clustering reads). Each robot is a deployed robot of the
    ``reality:`` section (if any).
    """
    context = adaptation_context(cfg, repertoire, conditions, basis)
    fc = cfg.fleet
    agent = wave_agent(cfg, wave, model, previous)
    experiment = fleet_experiment(cfg)
    # One archive per fleet experiment; later waves (with a newer model) add to it under new
    # experience ids.
    archive_root = cfg.stage_dir("archive", task_key(run_robot_batch, context, experiment))
    fleet_key = task_key(run_robot_batch, context, experiment, model, wave)
    base = cfg.stage_dir("fleet", fleet_key)
    per_wave = math.ceil(fc.n_robots / fc.waves)
    start, stop = wave * per_wave, min((wave + 1) * per_wave, fc.n_robots)
    # The ground truth of every robot deployed so far (scoring only); this wave's robots.
    truth_so_far = fleet_situations(cfg, stop)
    truth = truth_so_far.iloc[start:stop].reset_index(drop=True)
    reality = cfg.reality.deployed()
    bounds = OutcomeBounds.from_repertoire(repertoire.load(), repertoire.repertoire_id)
    archive = ExperienceArchive(
        archive_root, repertoire.repertoire_id, repertoire.n_policies, bounds=bounds
    )
    settings = cfg.sim.settings()
    task = TaskSettings.from_config(cfg.arena)
    duration = settings.policy_duration + settings.settle_duration
    with mlflow_run(cfg, "fleet", parent_run_id, sections=("fleet", "arena", "mcts")) as run:
        batches, wave_ids = [], []
        for b0 in range(0, len(truth), cfg.fleet.batch_size):
            jobs = fleet_jobs(
                truth.iloc[b0 : b0 + cfg.fleet.batch_size],
                agent,
                str(context.path),
                settings,
                task,
                cfg.mcts.model_dump(),
                cfg.deployment_stage_seed,
                fleet_key[:8],
                str(model.model_dir) if model else None,
                reality,
            )
            wave_ids += [j.experience_id for j in jobs]
            batches.append(
                run_robot_batch.submit(
                    jobs, base / f"batch-{b0:05d}.parquet", cfg.workers, dask_address
                )
            )
        steps = upload_batches(archive, batches, fleet_key, duration)
        experience_ids = (*(previous.experience_ids or ()), *wave_ids) if previous else wave_ids
        result = FleetArtifact(
            archive_root,
            fleet_key,
            repertoire,
            context,
            base / "steps.parquet",
            len(experience_ids),
            tuple(experience_ids),
        )
        write_parquet(truth_so_far, result.ground_truth)
        write_parquet(steps, result.steps)
        per_robot = report.robot_metrics(
            steps, cfg.arena.n_targets, cfg.arena.max_actions_per_target
        ).merge(truth[["robot_id", "situation"]], on="robot_id")
        write_parquet(per_robot, base / ROBOTS_FILE)
        log_wave(run, per_robot, truth, result, archive.n_experiences, wave, agent)
        run.artifact(base / ROBOTS_FILE)
        run.artifact(result.steps)
    print(per_robot.groupby("situation")[["actions_per_target", "success_rate"]].mean().to_string())
    return result


def wave_agent(cfg: ExperimentConfig, wave: int, model: ClusterArtifact | None, previous) -> str:
    """The method wave ``wave`` adapts with (``fleet.agent``, then ``fleet.wave_agent``;
    ``auto``: the headline method once a model exists), checked against what it is given."""
    fc = cfg.fleet
    if not 0 <= wave < fc.waves:
        raise ValueError(f"wave {wave} outside the fleet's {fc.waves} waves")
    if (wave > 0) != (previous is not None):
        raise ValueError(f"wave {wave} needs the wave before it exactly when wave > 0")
    agent = fc.agent if wave == 0 else fc.wave_agent
    agent = agent if agent != AUTO_AGENT else (HEADLINE if model else REFERENCE)
    if method_spec(agent).fleet_model and model is None:
        raise ValueError(
            f"wave {wave} adapts with {agent!r} but no cluster model was given: re-cluster "
            f"first, or use fleet.agent {REFERENCE!r} / {AUTO_AGENT!r}"
        )
    return agent


def upload_batches(archive, batches, fleet_key: str, duration: float) -> pd.DataFrame:
    """Each finished robot batch's steps uploaded to the archive, in batch order; all steps."""
    all_steps = []
    for i, fut in enumerate(batches):
        steps = pd.read_parquet(fut.result())
        upload = upload_fleet_steps(archive, steps, f"{fleet_key}-batch{i:04d}", duration)
        print(
            f"batch {i}: {upload.n_added} experiences uploaded, {upload.n_skipped} already archived"
        )
        all_steps.append(steps)
    return pd.concat(all_steps, ignore_index=True)


def log_wave(run, per_robot, truth, result, archive_experiences: int, wave: int, agent) -> None:
    """A wave's per-robot and summary metrics in its MLflow run."""
    for i, r in enumerate(per_robot.itertuples()):
        run.metrics(
            {"actions_per_target": r.actions_per_target, "success_rate": r.success_rate}, step=i
        )
    for situation, n in truth["situation"].value_counts().items():
        run.metrics({f"experiences.{situation}": int(n)})
    mean_apt = float(per_robot["actions_per_target"].mean())
    run.metrics(
        {
            "robots": len(truth),
            "experiences_so_far": result.n_experiences,
            "archive_experiences": archive_experiences,
            "mean_actions_per_target": mean_apt,
        }
    )
    # The collaborative-learning curve over time: one point per wave.
    run.metrics({"wave_actions_per_target": mean_apt}, step=wave)
    run.params({"wave": wave, "agent": agent})
