"""Tasks of the re-clustering stage: Gibbs sampling into a new model version, its scores."""

from __future__ import annotations

import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd
from prefect import get_run_logger, task

from clusterte.adapt.context import AdaptationContext
from clusterte.archive import ExperienceArchive
from clusterte.model_store import ModelStore
from clusterte.plotting import plt
from clusterte.priors import ClusterModel
from clusterte.reclustering import (
    cluster_experiences,
    cluster_scores,
    extend_model,
    subcluster_table,
)
from tasks.artifacts import ClusterArtifact, FleetArtifact
from tasks.common import save_figure, write_json, write_parquet

if TYPE_CHECKING:
    from clusterte.config import ClusteringConfig


def open_archive(fleet: FleetArtifact) -> ExperienceArchive:
    return ExperienceArchive(
        fleet.archive_root, fleet.repertoire.repertoire_id, fleet.repertoire.n_policies
    )


@task(name="gibbs-recluster")
def recluster_task(
    fleet: FleetArtifact, clustering: ClusteringConfig, seed: int, store_root: Path
) -> tuple[ClusterArtifact, list[dict], float]:
    """Cluster every archived experience into a new version of the store at ``store_root``.

    Warm-starts from the store's newest model; skips (returns that model) if no experience
    arrived since. A store holds the models of one archive and one clustering setting, so a
    changed setting starts a new store instead of reusing a stale model.
    """
    logger = get_run_logger()
    store = ModelStore(store_root)
    experiences = open_archive(fleet).experiences()
    previous_dir = store.latest()
    previous = ClusterModel.load(previous_dir) if previous_dir else None
    ids = [e[0] for e in experiences]
    if previous is not None and set(previous.experience_ids) == set(ids):
        logger.info("no new experiences since %s: skipping", previous_dir.name)
        artifact = ClusterArtifact(
            previous_dir, store.version_of(previous_dir), True, len(ids), previous.n_clusters
        )
        return artifact, [], 0.0
    if not experiences:
        raise ValueError(
            f"the archive {fleet.archive_root} holds no experiences: deploy the fleet first"
        )
    ctx = AdaptationContext.load(fleet.context.path)
    t0 = time.perf_counter()

    def progress(rec: dict) -> None:
        logger.info(
            "sweep %s: %s clusters, log p = %.1f, %.2f s",
            rec.get("sweep"),
            rec.get("n_clusters"),
            rec.get("log_prob", float("nan")),
            rec.get("seconds", float("nan")),
        )

    model, trace = cluster_experiences(
        experiences,
        ctx,
        clustering,
        seed,
        init=previous,
        progress=progress,
        repertoire_id=fleet.repertoire.repertoire_id,
        feature_spec={"kind": ctx.features_kind},
    )
    extend_model(model, experiences, ctx, clustering, seed, init=previous, progress=progress)
    if model.finetuned is not None:
        fit = model.finetuned.basis_fit or {}
        logger.info(
            "fine-tuned basis (penalty %s): held-out error %s m vs SVD %s m; %s clusters",
            fit.get("penalty"),
            fit.get("heldout_error"),
            fit.get("heldout_error_svd"),
            model.finetuned.n_clusters,
        )
    if model.subclusters:
        logger.info("%d sub-clusters in %d clusters", len(model.subclusters), model.n_clusters)

    def write(directory: Path) -> None:
        model.save(directory)
        write_parquet(pd.DataFrame(trace), directory / "trace.parquet")
        trace_plot(trace, directory / "trace.png")

    version, out = store.save(write)
    seconds = time.perf_counter() - t0
    scalar_trace = [
        {k: v for k, v in t.items() if isinstance(v, int | float | str | None)} for t in trace
    ]
    return (
        ClusterArtifact(out, version, False, len(ids), model.n_clusters),
        scalar_trace,
        seconds,
    )


@task(name="score-clusters")
def score_clusters(model_dir: Path, ground_truth: Path, out_dir: Path) -> dict:
    """ARI / NMI against the hidden situations (evaluation only: never an input to adaptation)."""
    df, table, scores = cluster_scores(ClusterModel.load(model_dir), pd.read_parquet(ground_truth))
    out = Path(out_dir)
    write_parquet(df, out / "assignments.parquet")
    write_parquet(table.reset_index(), out / "contingency.parquet")
    fig, ax = plt.subplots(figsize=(1.2 + 0.5 * table.shape[1], 0.6 + 0.4 * table.shape[0]))
    ax.imshow(table.to_numpy(), cmap="Blues")
    for (i, j), v in np.ndenumerate(table.to_numpy()):
        ax.text(j, i, str(v), ha="center", va="center", fontsize=8)
    ax.set(
        xticks=range(table.shape[1]),
        xticklabels=table.columns,
        yticks=range(table.shape[0]),
        yticklabels=table.index,
        xlabel="cluster",
        title="hidden situation x cluster",
    )
    save_figure(fig, out / "contingency.png")
    write_json(scores, out / "scores.json")
    (out / "contingency.txt").write_text(table.to_string())
    model = ClusterModel.load(model_dir)
    truth = pd.read_parquet(ground_truth)
    for name, m in (("subclusters", model), ("finetuned_subclusters", model.finetuned)):
        if m is not None and m.subclusters:
            subs = subcluster_table(m, truth)
            write_parquet(subs, out / f"{name}.parquet")
            save_figure(subcluster_plot(subs), out / f"{name}.png")
    return scores


def subcluster_plot(subs: pd.DataFrame):
    """Stacked bars: each sub-cluster's members by hidden situation, grouped by cluster."""
    wide = subs.pivot_table(
        index=["cluster", "subcluster"], columns="situation", values="n", fill_value=0
    )
    fig, ax = plt.subplots(figsize=(1.5 + 0.35 * len(wide), 3.6))
    bottom = np.zeros(len(wide))
    for k, situation in enumerate(wide.columns):
        ax.bar(
            range(len(wide)), wide[situation], bottom=bottom, label=situation, color=f"C{k % 10}"
        )
        bottom += wide[situation].to_numpy()
    ax.set_xticks(range(len(wide)), [f"{c}.{j}" for c, j in wide.index], rotation=90, fontsize=7)
    ax.set(
        xlabel="cluster.sub-cluster", ylabel="experiences", title="sub-clusters by hidden situation"
    )
    ax.legend(fontsize=6, ncol=2, loc="upper right")
    fig.tight_layout()
    return fig


def trace_plot(trace: list[dict], path: Path) -> Path:
    t = pd.DataFrame(trace)
    fig, ax = plt.subplots(1, 2, figsize=(9, 3.2))
    ax[0].plot(t["sweep"], t["log_prob"], marker="o")
    ax[0].set(xlabel="sweep", ylabel="joint log probability")
    ax[1].plot(t["sweep"], t["n_clusters"], marker="o", color="C1")
    ax[1].set(xlabel="sweep", ylabel="clusters")
    fig.tight_layout()
    return save_figure(fig, path)
