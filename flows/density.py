"""The within-world dose-response (issue #30): fleet methods re-fitted on nested subsets of one
draw's archive and run again on its seen cases (:mod:`clusterte.density`)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from clusterte import report
from clusterte.cases import CaseSetup, case_jobs
from clusterte.config import ExperimentConfig
from clusterte.density import DENSITY_TEST_SET, density_closures, density_rows
from clusterte.fleet import TaskSettings
from clusterte.methods import model_parts_of
from clusterte.robustness import ClosureData
from clusterte.test_sets import REFERENCE, SEEN
from tasks.adapt import run_robot_batch
from tasks.artifacts import EvaluationArtifact, FleetArtifact
from tasks.caching import task_key
from tasks.density import density_model


@dataclass(frozen=True)
class DensityResult:
    """One draw's dose-response: a row per (method, level) and the paired data to pool."""

    table: pd.DataFrame
    data: dict[tuple[str, int], ClosureData | None]


def level_jobs(cfg: ExperimentConfig, cases: pd.DataFrame, model_dir: Path, level: int, methods,
               planner_seeds: int, context_path: str):  # fmt: skip
    """The seen cases' jobs of ``methods`` with the level's model: the same test robots,
    targets and planner seeds as the evaluation's (its case seeds), test set
    ``density-<level>``, no intact reference."""
    settings, task = cfg.sim.settings(), TaskSettings.from_config(cfg.arena)
    reality = cfg.reality.deployed()
    test_set = f"{DENSITY_TEST_SET}-{level}"
    jobs = []
    setup = CaseSetup(
        methods,
        context_path,
        settings,
        task,
        cfg.mcts.model_dump(),
        {1.0: str(model_dir)},
        planner_seeds=planner_seeds,
        reality=reality,
        reality_seed=cfg.deployment_stage_seed,
    )
    for case in cases[cases["test_set"] == SEEN].itertuples():
        for job in case_jobs(case, setup, {}):
            if dict(job.tags)["test_set"] == REFERENCE:
                continue
            tags = tuple(("test_set", test_set) if k == "test_set" else (k, v) for k, v in job.tags)
            jobs.append(
                dataclasses.replace(job, tags=tags, experience_id=f"{job.experience_id}-d{level}")
            )
    return jobs


def density_response(
    cfg: ExperimentConfig,
    fleet: FleetArtifact,
    evaluation: EvaluationArtifact,
    levels,
    methods,
    planner_seeds: int = 1,
    dask_address: str | None = None,
) -> DensityResult:
    """For each level of robots per situation: the model of the nested subset
    (``tasks.density.density_model``), ``methods`` on the draw's seen cases with it, and each
    (method, level)'s gap closure against the evaluation's own rte and oracle episodes.

    Call it inside a flow (the robustness study's): the level fits are submitted to the flow's
    task runner, one after another, beside the episodes."""
    cases = pd.read_parquet(evaluation.files.cases)
    main_cases = pd.read_parquet(evaluation.files.case_metrics)
    level_cases = {}
    parts = tuple(sorted(model_parts_of(methods)))
    # The fits (one core each) run one after another beside the episodes (on the workers):
    # level n + 1's model is fitted while level n's episodes run.
    fits, previous = {}, None
    for level in levels:
        inputs = (fleet, cfg.clustering, cfg.deployment_stage_seed, int(level), parts)
        out_dir = cfg.stage_dir("models", "density", task_key(density_model, *inputs))
        previous = density_model.submit(*inputs, out_dir, wait_for=[previous] if previous else None)
        fits[level] = previous
    for level in levels:
        model_dir = fits[level].result()
        jobs = level_jobs(
            cfg, cases, model_dir, int(level), methods, planner_seeds, str(fleet.context.path)
        )
        runs = cfg.stage_dir("runs", task_key(run_robot_batch, jobs) + ".parquet")
        actions = pd.read_parquet(run_robot_batch(jobs, runs, cfg.workers, dask_address))
        episodes = report.episode_metrics(
            actions, cfg.arena.n_targets, cfg.arena.max_actions_per_target
        )
        level_cases[int(level)] = density_rows(report.case_metrics(episodes), int(level))
        print(f"density {level} robots per situation: {len(jobs)} runs")
    table, data = density_closures(main_cases, level_cases, methods)
    return DensityResult(table, data)
