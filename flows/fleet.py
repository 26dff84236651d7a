"""Stage 4: the simulated fleet adapts in hidden situations and uploads to the archive."""

from __future__ import annotations

import pandas as pd
from prefect import flow

from clusterte.adapt.episode import episode_summary
from clusterte.archive import ExperienceArchive, experience_frame
from clusterte.config import load_config
from clusterte.fleet import RobotJob, draw_situations
from flows.tracking import mlflow_run
from tasks.adapt import build_context, mcts_settings, outputs_dir, run_robot_batch, task_settings
from tasks.common import content_key, write_parquet
from tasks.recluster import latest_model_dir

FLEET_STREAM = 10


def context_for(config_path: str, cfg, repertoire: dict, conditions: dict, basis: dict) -> str:
    # Only what the context holds: the RTE kernel, the cluster prior inputs, the intact weight.
    c = cfg.clustering
    key = content_key(
        basis["key"],
        cfg.section_hash("rte"),
        c.kernel.model_dump(mode="json"),
        c.features,
        cfg.evaluation.intact_prior_weight,
    )
    out = outputs_dir(cfg, "context", key, "context.npz")
    return build_context(
        config_path,
        key,
        repertoire["repertoire"],
        conditions["outcomes"],
        conditions["conditions"],
        basis["basis"],
        str(out),
    )


def upload(archive: ExperienceArchive, steps: pd.DataFrame, batch: str, duration: float) -> dict:
    """Each robot's valid actions become one experience (steps renumbered 0..n-1)."""
    added = skipped = 0
    frames = []
    for (robot, exp), g in steps.groupby(["robot_id", "experience_id"], sort=True):
        g = g[g["valid"]].sort_values("step")
        if g.empty:
            continue
        frames.append(
            experience_frame(
                robot,
                exp,
                g["policy_id"].to_numpy(),
                g[["dx", "dy", "dyaw"]].to_numpy(),
                g[["start_x", "start_y", "start_yaw"]].to_numpy(),
                (g["time"] - duration).to_numpy(),
                batch,
                archive.repertoire_id,
            )
        )
    if frames:
        report = archive.append(pd.concat(frames, ignore_index=True), batch)
        added, skipped = report.n_added, report.n_skipped
    return {"added": added, "skipped": skipped}


@flow(name="deploy-fleet", log_prints=True)
def deploy_fleet(
    config_path: str,
    repertoire: dict,
    conditions: dict,
    basis: dict,
    model_dir: str | None = None,
    dask_address: str | None = None,
    parent_run_id: str | None = None,
) -> dict:
    cfg = load_config(config_path)
    ctx_path = context_for(config_path, cfg, repertoire, conditions, basis)
    world = cfg.world_distribution()
    # One archive per fleet experiment; later waves (agent "auto" with a newer model) add to it
    # under new experience ids.
    archive_root = outputs_dir(
        cfg,
        "archive",
        content_key(ctx_path, cfg.section_hash("seed", "sim", "arena", "mcts", "fleet")),
    )
    truth = draw_situations(world, cfg.fleet.n_robots, cfg.seed, stream=FLEET_STREAM)
    if model_dir is None and cfg.fleet.agent != "rte":
        # Only a model of this experiment's own archive (never one left by another config).
        latest = latest_model_dir(archive_root.parent / (archive_root.name + "-models"))
        model_dir = str(latest) if latest else None
    agent = cfg.fleet.agent if cfg.fleet.agent != "auto" else ("proposed" if model_dir else "rte")
    if agent == "proposed" and not model_dir:
        raise ValueError(
            "fleet.agent is 'proposed' but no cluster model exists yet: run the re-clustering first or use 'rte'/'auto'"
        )
    fleet_key = content_key(
        ctx_path, cfg.section_hash("seed", "sim", "arena", "mcts", "fleet"), model_dir
    )
    base = outputs_dir(cfg, "fleet", fleet_key)
    archive = ExperienceArchive(archive_root, repertoire["repertoire_id"], repertoire["n_policies"])
    settings, tsk, mcts = cfg.sim.settings(), task_settings(cfg), mcts_settings(cfg)
    duration = settings.policy_duration + settings.settle_duration
    with mlflow_run(cfg, "fleet", parent_run_id, sections=("fleet", "arena", "mcts")) as run:
        batches = []
        for b0 in range(0, len(truth), cfg.fleet.batch_size):
            rows = truth.iloc[b0 : b0 + cfg.fleet.batch_size]
            jobs = [
                RobotJob(
                    r.robot_id,
                    f"{r.robot_id}-ep{fleet_key[:8]}",
                    r.spec,
                    cfg.seed * 100003 + int(r.robot_id.split("-")[1]),
                    agent,
                    ctx_path,
                    settings,
                    tsk,
                    mcts,
                    model_dir,
                )
                for r in rows.itertuples()
            ]
            batches.append(
                run_robot_batch.submit(
                    config_path,
                    content_key(fleet_key, b0),
                    jobs,
                    str(base / f"batch-{b0:05d}.parquet"),
                    dask_address,
                )
            )
        all_steps = []
        for i, fut in enumerate(batches):
            steps = pd.read_parquet(fut.result())
            report = upload(archive, steps, f"{fleet_key}-batch{i:04d}", duration)
            print(
                f"batch {i}: {report['added']} experiences uploaded, {report['skipped']} already archived"
            )
            all_steps.append(steps)
        steps = pd.concat(all_steps, ignore_index=True)
        write_parquet(truth, archive_root.parent / f"{archive_root.name}-ground_truth.parquet")
        write_parquet(steps, base / "steps.parquet")
        per_robot = []
        for robot, g in steps.groupby("robot_id"):
            per_robot.append(
                {
                    "robot_id": robot,
                    **episode_summary(g, cfg.arena.n_targets, cfg.arena.max_actions_per_target),
                }
            )
        per_robot = pd.DataFrame(per_robot).merge(truth[["robot_id", "situation"]], on="robot_id")
        write_parquet(per_robot, base / "robots.parquet")
        for i, r in enumerate(per_robot.itertuples()):
            run.metrics(
                {"actions_per_target": r.actions_per_target, "success_rate": r.success_rate}, step=i
            )
        for situation, n in truth["situation"].value_counts().items():
            run.metrics({f"experiences.{situation}": int(n)})
        run.metrics(
            {
                "robots": len(truth),
                "archive_experiences": archive.n_experiences,
                "mean_actions_per_target": float(per_robot["actions_per_target"].mean()),
            }
        )
        run.artifact(base / "robots.parquet")
        run.artifact(base / "steps.parquet")
    print(per_robot.groupby("situation")[["actions_per_target", "success_rate"]].mean().to_string())
    return {
        "archive": str(archive_root),
        "ground_truth": str(archive_root.parent / f"{archive_root.name}-ground_truth.parquet"),
        "context": ctx_path,
        "steps": str(base / "steps.parquet"),
        "n_experiences": archive.n_experiences,
        "repertoire_id": repertoire["repertoire_id"],
        "n_policies": repertoire["n_policies"],
    }
