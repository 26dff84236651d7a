"""Tasks of the evaluation stage: oracle priors, fleet-fraction models, the report."""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd
from prefect import task

from clusterte import report
from clusterte.adapt.context import AdaptationContext, OraclePrior
from clusterte.condition_outcomes import DIMS
from clusterte.reclustering import cluster_experiences
from tasks.artifacts import FleetArtifact
from tasks.caching import STAGE_CACHE
from tasks.common import save_figure, write_json, write_parquet
from tasks.conditions import read_reset_free
from tasks.recluster import FIT_RECORD, experiences_digest, read_experiences

if TYPE_CHECKING:
    from clusterte.config import ArenaConfig, ClusteringConfig


@task(name="oracle-prior", cache_policy=STAGE_CACHE, persist_result=True)
def oracle_prior(
    condition_table: Path, noise_table: Path | None, noise_var: tuple, out_path: Path
) -> Path:
    """The ``oracle`` prior: the test condition's own outcomes from a reset (flipped rollouts
    keep their measured displacement, non-finite ones are NaN) and its measured reset-free
    noise (``noise_var`` when not measured)."""
    table = pd.read_parquet(condition_table).sort_values("policy_id")
    outcomes = table[list(DIMS)].to_numpy(copy=True)
    outcomes[table["nonfinite"].to_numpy(bool)] = np.nan
    noise = read_reset_free(noise_table).noise_var() if noise_table else np.asarray(noise_var)
    return OraclePrior(outcomes, noise).save(out_path)


@task(name="oracle-rf-prior", cache_policy=STAGE_CACHE, persist_result=True)
def oracle_rf_prior(chains_table: Path, out_path: Path) -> Path:
    """The ``oracle_rf`` prior: each policy's mean outcome over reset-free chains in the test
    condition, and the chains' spread as its noise."""
    rf = read_reset_free(chains_table)
    return OraclePrior(rf.mean(), rf.noise_var()).save(out_path)


@task(name="fraction-model", cache_policy=STAGE_CACHE, persist_result=True)
def fraction_model(
    fleet: FleetArtifact,
    clustering: ClusteringConfig,
    seed: int,
    fraction: float,
    out_dir: Path,
) -> Path | None:
    """A cluster model fitted on the first ``fraction`` of the fleet's experiences (robot order),
    with its fit record (``fit.json``: experience count and content hash)."""
    experiences, records = read_experiences(fleet)
    n = math.ceil(fraction * len(experiences))
    if n == 0:
        return None
    ctx = AdaptationContext.load(fleet.context.path)
    model, _ = cluster_experiences(
        experiences[:n], ctx, clustering, seed, repertoire_id=fleet.repertoire.repertoire_id
    )
    model.save(out_dir)
    used = records[records["experience_id"].isin({e[0] for e in experiences[:n]})]
    record = {"experiences_hash": experiences_digest(used), "n_experiences": n}
    write_json(record, Path(out_dir) / FIT_RECORD)
    return Path(out_dir)


@task(name="evaluation-report")
def write_report(
    actions_path: Path,
    arena: ArenaConfig,
    baselines: list[str],
    n_boot: int,
    seed: int,
    out_dir: Path,
    variants: tuple[str, ...] = (),
) -> dict:
    """Metrics, paired tests, plots and Markdown of every method (``summary.json``)."""
    out = Path(out_dir)
    actions = pd.read_parquet(actions_path)
    episodes = report.episode_metrics(actions, arena.n_targets, arena.max_actions_per_target)
    write_parquet(report.capability_recovered(episodes), out / "episodes.parquet")
    # A case's metric is the mean over its planner replicates (paired tests pair cases).
    cap = report.capability_recovered(report.case_metrics(episodes))
    write_parquet(cap, out / "cases_metrics.parquet")
    calibration = report.calibration(actions)
    write_parquet(calibration, out / "calibration.parquet")
    summary = report.summarize(
        cap, baselines, n_boot=n_boot, seed=seed, calibration=calibration, variants=variants
    )
    (out / "results.md").write_text(report.markdown_table(summary))
    main = report.main_fraction(actions[actions["test_set"] != "reference"])
    save_figure(report.plot_learning_curves(main, arena.n_targets), out / "learning_curves.png")
    save_figure(report.plot_prediction_error(main), out / "prediction_error.png")
    missing = main[(main["method"] == "rte") & main["condition"].str.contains("missing")]
    if len(missing):
        save_figure(
            report.plot_prediction_error(missing), out / "rte_missing_leg_prediction_error.png"
        )
        summary["rte_missing_leg_prediction_error"] = report.prediction_error_by_index(
            missing
        ).to_dict("list")
    write_json(summary, out / "summary.json")
    if (main["method"] == "proposed").any():
        save_figure(report.plot_cluster_weights(main), out / "cluster_weights.png")
    for test_set in sorted(main["test_set"].unique()):
        case = sorted(main.loc[main["test_set"] == test_set, "case"].unique())[0]
        save_figure(
            report.plot_paths(main, case, list(arena.bounds), target_radius=arena.target_radius),
            out / f"paths_{test_set}.png",
        )
    for test_set in sorted(cap.loc[cap["test_set"] != "reference", "test_set"].unique()):
        save_figure(report.plot_by_condition(cap, test_set), out / f"by_condition_{test_set}.png")
    collab = cap[cap["method"].isin(["proposed", "rte"]) & (cap["test_set"] == "seen")]
    if collab["fleet_fraction"].nunique() > 1:
        save_figure(report.plot_collab_curve(collab), out / "collab_curve.png")
    return summary
