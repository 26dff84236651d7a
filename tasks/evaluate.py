"""Tasks of the evaluation stage: oracle outcomes, fleet-fraction models, the report."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd
from prefect import task
from prefect.cache_policies import INPUTS, TASK_SOURCE

from clusterte import report
from clusterte.adapt.context import AdaptationContext
from clusterte.archive import ExperienceArchive
from clusterte.config import load_config
from clusterte.dp import gibbs_cluster
from tasks.common import save_figure, write_json, write_parquet
from tasks.recluster import dp_config

CACHE = INPUTS - "config_path" + TASK_SOURCE


@task(name="oracle-outcomes", cache_policy=INPUTS + TASK_SOURCE, persist_result=True)
def oracle_outcomes(condition_parquet: str, out_path: str) -> str:
    """The test condition's own outcomes (K, 3) as .npy; invalid rollouts -> NaN."""
    df = pd.read_parquet(condition_parquet).sort_values("policy_id")
    out = df[["dx", "dy", "dyaw"]].to_numpy(copy=True)
    out[(df["flipped"] | df["nonfinite"]).to_numpy()] = np.nan
    Path(out_path).parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(out_path).with_suffix(".tmp.npy")
    np.save(tmp, out)
    tmp.replace(out_path)
    return out_path


@task(name="fraction-model", cache_policy=CACHE, persist_result=True)
def fraction_model(
    config_path: str,
    archive_root: str,
    repertoire_id: str,
    n_policies: int,
    context_path: str,
    fraction: float,
    out_dir: str,
) -> str | None:
    """A cluster model fitted on the first ``fraction`` of the archive's experiences (robot order)."""
    archive = ExperienceArchive(archive_root, repertoire_id, n_policies)
    experiences = archive.experiences()
    n = math.ceil(fraction * len(experiences))
    if n == 0:
        return None
    cfg = load_config(config_path)
    ctx = AdaptationContext.load(context_path)
    sim = ctx.sim_outcomes_filled()
    model, _ = gibbs_cluster(
        experiences[:n],
        ctx.features(),
        ctx.intact,
        ctx.vectors,
        sim,
        dp_config(cfg, ctx),
        repertoire_id=repertoire_id,
    )
    model.save(out_dir)
    return out_dir


@task(name="evaluation-report")
def write_report(
    actions_path: str,
    n_targets: int,
    max_actions: int,
    baselines: list[str],
    bounds: list[float],
    n_boot: int,
    seed: int,
    out_dir: str,
) -> dict:
    out = Path(out_dir)
    actions = pd.read_parquet(actions_path)
    episodes = report.episode_metrics(actions, n_targets, max_actions)
    cap = report.capability_recovered(episodes)
    write_parquet(cap, out / "episodes.parquet")
    summary = report.summarize(cap, baselines, n_boot=n_boot, seed=seed)
    (out / "results.md").write_text(report.markdown_table(summary))
    main = report.main_fraction(actions[actions["test_set"] != "reference"])
    save_figure(report.plot_learning_curves(main, n_targets), out / "learning_curves.png")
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
        save_figure(report.plot_paths(main, case, bounds), out / f"paths_{test_set}.png")
    collab = cap[cap["method"].isin(["proposed", "rte"]) & (cap["test_set"] == "seen")]
    if collab["fleet_fraction"].nunique() > 1:
        save_figure(report.plot_collab_curve(collab), out / "collab_curve.png")
    return summary
