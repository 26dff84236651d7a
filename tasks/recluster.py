"""Tasks of the re-clustering stage: Gibbs sampling, model versions, clustering scores."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pandas as pd
from prefect import get_run_logger, task
from sklearn.metrics import adjusted_rand_score, normalized_mutual_info_score

from clusterte.adapt.context import AdaptationContext
from clusterte.archive import ExperienceArchive
from clusterte.config import load_config
from clusterte.dp import DPConfig, gibbs_cluster
from clusterte.plotting import plt
from clusterte.priors import ClusterModel
from tasks.common import save_figure, write_json, write_parquet

LATEST = "LATEST"


def latest_model_dir(models_root: Path) -> Path | None:
    pointer = Path(models_root) / LATEST
    if not pointer.is_file():
        return None
    path = Path(models_root) / pointer.read_text().strip()
    return path if (path / ClusterModel.JSON_NAME).is_file() else None


def dp_config(cfg, ctx: AdaptationContext) -> DPConfig:
    c = cfg.clustering
    q = ctx.features().shape[1]
    return DPConfig(
        sweeps=c.sweeps,
        burn_in=c.burn_in,
        p0=c.p0,
        n0=c.n0,
        kernel_kind=c.kernel.kind,
        default_kernels=ctx.kernels("cluster", q),
        mle_restarts=c.mle_restarts,
        lengthscale_bounds=tuple(c.lengthscale_bounds),
        signal_var_bounds=tuple(c.signal_var_bounds),
        noise_var_bounds=tuple(c.noise_var_bounds),
        mle_max_experiences=c.mle_max_experiences,
        coef_prior_scale=c.coefficient_prior_scale,
        seed=cfg.seed,
    )


@task(name="gibbs-recluster")
def recluster_task(
    config_path: str,
    archive_root: str,
    repertoire_id: str,
    n_policies: int,
    context_path: str,
    models_root: str,
) -> dict:
    """Cluster every archived experience; warm-starts from the newest model; skips if nothing is new."""
    cfg = load_config(config_path)
    logger = get_run_logger()
    archive = ExperienceArchive(archive_root, repertoire_id, n_policies)
    experiences = archive.experiences()
    previous_dir = latest_model_dir(Path(models_root))
    previous = ClusterModel.load(previous_dir) if previous_dir else None
    ids = [e[0] for e in experiences]
    if previous is not None and set(previous.experience_ids) == set(ids):
        logger.info("no new experiences since %s: skipping", previous_dir.name)
        return {
            "skipped": True,
            "model_dir": str(previous_dir),
            "n_experiences": len(ids),
            "n_clusters": previous.n_clusters,
        }
    if not experiences:
        raise ValueError(f"the archive {archive_root} holds no experiences: deploy the fleet first")
    ctx = AdaptationContext.load(context_path)
    t0 = time.perf_counter()

    def progress(rec: dict) -> None:
        logger.info(
            "sweep %s: %s clusters, log p = %.1f, %.2f s",
            rec.get("sweep"),
            rec.get("n_clusters"),
            rec.get("log_prob", float("nan")),
            rec.get("seconds", float("nan")),
        )

    sim = ctx.sim_outcomes_filled()
    model, trace = gibbs_cluster(
        experiences,
        ctx.features(),
        ctx.intact,
        ctx.vectors,
        sim,
        dp_config(cfg, ctx),
        init=previous,
        progress=progress,
        repertoire_id=repertoire_id,
        feature_spec={"kind": ctx.features_kind},
    )
    version = 1 + (int(previous_dir.name[1:]) if previous_dir else 0)
    while True:  # claim the version directory atomically: a concurrent run takes the next one
        out = Path(models_root) / f"v{version:04d}"
        try:
            out.mkdir(parents=True, exist_ok=False)
            break
        except FileExistsError:
            version += 1
    model.save(out)
    write_parquet(pd.DataFrame(trace), out / "trace.parquet")
    (Path(models_root) / (LATEST + ".tmp")).write_text(out.name)
    (Path(models_root) / (LATEST + ".tmp")).replace(Path(models_root) / LATEST)
    return {
        "skipped": False,
        "model_dir": str(out),
        "version": version,
        "n_experiences": len(ids),
        "n_clusters": model.n_clusters,
        "warm_start": previous_dir.name if previous_dir else None,
        "seconds": time.perf_counter() - t0,
        "trace": [
            {k: v for k, v in t.items() if isinstance(v, int | float | str | None)} for t in trace
        ],
    }


@task(name="score-clusters")
def score_clusters(model_dir: str, ground_truth_path: str, out_dir: str) -> dict:
    """ARI / NMI against the hidden situations (evaluation only: never an input to adaptation)."""
    model = ClusterModel.load(model_dir)
    truth = pd.read_parquet(ground_truth_path)
    robot_of = {e: e.rsplit("-ep", 1)[0] for e in model.experience_ids}
    labels = model.assignment()
    situation = truth.set_index("robot_id")["situation"]
    df = pd.DataFrame({"experience_id": model.experience_ids, "cluster": labels})
    df["situation"] = [situation.get(robot_of[e], "unknown") for e in model.experience_ids]
    table = pd.crosstab(df["situation"], df["cluster"])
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
    merges = {
        int(c): sorted(table.index[table[c] > 0].tolist())
        for c in table.columns
        if (table[c] > 0).sum() > 1
    }
    scores = {
        "ari": float(adjusted_rand_score(df["situation"], df["cluster"])),
        "nmi": float(normalized_mutual_info_score(df["situation"], df["cluster"])),
        "n_clusters": int(model.n_clusters),
        "n_situations": int(df["situation"].nunique()),
        "merged": merges,
    }
    write_json(scores, out / "scores.json")
    (out / "contingency.txt").write_text(table.to_string())
    return scores


def trace_plot(trace: list[dict], path: Path) -> Path:
    t = pd.DataFrame(trace)
    fig, ax = plt.subplots(1, 2, figsize=(9, 3.2))
    ax[0].plot(t["sweep"], t["log_prob"], marker="o")
    ax[0].set(xlabel="sweep", ylabel="joint log probability")
    ax[1].plot(t["sweep"], t["n_clusters"], marker="o", color="C1")
    ax[1].set(xlabel="sweep", ylabel="clusters")
    fig.tight_layout()
    return save_figure(fig, path)
