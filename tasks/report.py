"""The report tasks: tables, tests, plots and Markdown of the evaluation and the re-clustering.

Apart from the fitting tasks (:mod:`tasks.evaluate`, :mod:`tasks.recluster`), so that a change
of a table, a test or a plot re-keys only these: the fitted models, their paths and the episodes
that read them stay cached (a report change regenerates the results in seconds).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import pandas as pd
from prefect import task

from clusterte import report
from clusterte.methods import HEADLINE, REFERENCE
from clusterte.priors import ClusterModel
from clusterte.reclustering import cluster_scores, subcluster_table
from clusterte.test_sets import SEEN
from tasks.artifacts import MODEL_TRACE, EvaluationFiles
from tasks.common import save_figure, write_json, write_parquet

if TYPE_CHECKING:
    from clusterte.config import ArenaConfig

__all__ = ["score_clusters", "write_report"]


@task(name="score-clusters")
def score_clusters(model_dir: Path, ground_truth: Path, out_dir: Path) -> dict:
    """ARI / NMI against the hidden situations (evaluation only: never an input to adaptation),
    the contingency and sub-cluster plots, and the Gibbs trace's (``trace.png``, from the model's
    ``trace.parquet``)."""
    model, truth = ClusterModel.load(model_dir), pd.read_parquet(ground_truth)
    df, table, scores = cluster_scores(model, truth)
    out = Path(out_dir)
    trace = Path(model_dir) / MODEL_TRACE
    if trace.is_file():
        records = pd.read_parquet(trace).to_dict("records")
        save_figure(report.plot_gibbs_trace(records), out / "trace.png")
    write_parquet(df, out / "assignments.parquet")
    write_parquet(table.reset_index(), out / "contingency.parquet")
    save_figure(report.plot_contingency(table), out / "contingency.png")
    write_json(scores, out / "scores.json")
    (out / "contingency.txt").write_text(table.to_string())
    for name, m in (("subclusters", model), ("finetuned_subclusters", model.finetuned)):
        if m is not None and m.subclusters:
            subs = subcluster_table(m, truth)
            write_parquet(subs, out / f"{name}.parquet")
            save_figure(report.plot_subclusters(subs), out / f"{name}.png")
    return scores


@task(name="evaluation-report")
def write_report(
    actions_path: Path,
    arena: ArenaConfig,
    baselines: list[str],
    n_boot: int,
    seed: int,
    out_dir: Path,
    variants: tuple[str, ...] = (),
    attribution: tuple[str, ...] = (),
    primary: tuple[tuple[str, str], ...] = (),
) -> dict:
    """Metrics, paired tests, plots and Markdown of every method (``summary.json``)."""
    out = Path(out_dir)
    files = EvaluationFiles(out)
    actions = pd.read_parquet(actions_path)
    episodes = report.episode_metrics(actions, arena.n_targets, arena.max_actions_per_target)
    write_parquet(report.capability_recovered(episodes), files.episodes)
    # A case's metric is the mean over its planner replicates (paired tests pair cases).
    cap = report.capability_recovered(report.case_metrics(episodes))
    write_parquet(cap, files.case_metrics)
    calibration = report.calibration(actions)
    write_parquet(calibration, files.calibration)
    summary = report.summarize(
        cap,
        baselines,
        n_boot=n_boot,
        seed=seed,
        calibration=calibration,
        variants=variants,
        attribution=attribution,
        primary=primary,
    )
    files.results.write_text(report.markdown_table(summary))
    main = report.main_fraction(actions[actions["test_set"] != "reference"])
    save_figure(report.plot_learning_curves(main, arena.n_targets), out / "learning_curves.png")
    save_figure(report.plot_prediction_error(main), out / "prediction_error.png")
    missing = main[(main["method"] == REFERENCE) & main["condition"].str.contains("missing")]
    if len(missing):
        save_figure(
            report.plot_prediction_error(missing), out / "rte_missing_leg_prediction_error.png"
        )
        summary["rte_missing_leg_prediction_error"] = report.prediction_error_by_index(
            missing
        ).to_dict("list")
    write_json(summary, files.summary)
    save_figure(report.plot_method_means(summary), out / "method_means.png")
    if (main["method"] == HEADLINE).any():
        save_figure(report.plot_cluster_weights(main), out / "cluster_weights.png")
    for test_set in sorted(main["test_set"].unique()):
        case = sorted(main.loc[main["test_set"] == test_set, "case"].unique())[0]
        save_figure(
            report.plot_paths(main, case, list(arena.bounds), target_radius=arena.target_radius),
            out / f"paths_{test_set}.png",
        )
    for test_set in sorted(cap.loc[cap["test_set"] != "reference", "test_set"].unique()):
        save_figure(report.plot_by_condition(cap, test_set), out / f"by_condition_{test_set}.png")
    collab = cap[cap["method"].isin([HEADLINE, REFERENCE]) & (cap["test_set"] == SEEN)]
    if collab["fleet_fraction"].nunique() > 1:
        save_figure(report.plot_collab_curve(collab), out / "collab_curve.png")
    return summary
