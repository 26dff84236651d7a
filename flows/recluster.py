"""Stage 5: re-cluster the archived experiences (Dirichlet process), version and register it.

Runs inside the pipeline, after each fleet wave, on exactly the experiences of the waves so far
(a rerun finds the version fitted on them); and as a scheduled deployment (prefect.yaml) on the
whole archive: with no new experiences since the newest model of the same archive and
clustering settings it logs a skip and exits.
"""

from __future__ import annotations

import contextlib
from pathlib import Path

import pandas as pd
from mlflow.exceptions import MlflowException
from prefect import flow

from clusterte.condition_outcomes import DIMS
from clusterte.config import ExperimentConfig, load_config
from clusterte.model_store import ModelStore
from clusterte.priors import ClusterModel
from clusterte.reclustering import cluster_scores, subcluster_purity
from flows.tracking import mlflow_run
from tasks.artifacts import ClusterArtifact, FleetArtifact, load_pointer
from tasks.caching import task_key
from tasks.recluster import recluster_task
from tasks.report import score_clusters

CURRENT = "current"


def pointer_path(cfg: ExperimentConfig) -> Path:
    """Where the pipeline records the current archive and model for scheduled runs."""
    return Path(cfg.output_dir) / f"{cfg.name}-current.json"


def model_store_root(cfg: ExperimentConfig, fleet: FleetArtifact) -> Path:
    """One model store per archive and clustering setting (and the code that clusters)."""
    return fleet.models_root / task_key(
        recluster_task,
        fleet.archive_root.name,
        fleet.context,
        cfg.clustering,
        cfg.deployment_stage_seed,
    )


def register(run, model: ClusterArtifact, name: str) -> str:
    """Log the model directory and register it; alias ``current`` -> the newest complete version.

    Two re-clusterings may register at once (from the CLI, outside the scheduled deployment's
    concurrency limit): under a lock, the alias goes to the registered version with the highest
    model-store version of this store, so a slower older run never takes it back.
    """
    run.artifact(model.model_dir, "cluster_model")
    client = run.client
    with contextlib.suppress(MlflowException):  # already registered
        client.create_registered_model(name)
    source = f"{client.get_run(run.run_id).info.artifact_uri}/cluster_model"
    store = str(model.model_dir.parent)
    tags = {"store": store, "store_version": str(model.version)}
    version = client.create_model_version(name, source, run_id=run.run_id, tags=tags)
    with ModelStore(model.model_dir.parent).lock():
        # The newest complete version of this store, whoever registered it and in what order.
        same_store = [
            v
            for v in client.search_model_versions(f"name='{name}'")
            if v.tags.get("store") == store
        ]
        newest = max(same_store, key=lambda v: int(v.tags.get("store_version", 0)))
        client.set_registered_model_alias(name, CURRENT, newest.version)
    return version.version


def log_extensions(run, model: ClusterModel, ground_truth: Path) -> None:
    """MLflow metrics of the seed's §5 extensions, if the model has them: sub-clusters (count,
    purity against the hidden situations) and the fine-tuned basis (held-out reconstruction
    error of fleet outcomes vs the SVD basis; its model's ARI)."""
    truth = pd.read_parquet(ground_truth)
    if model.subclusters:
        purity = subcluster_purity(model, truth)
        run.metrics({"n_subclusters": len(model.subclusters), "subcluster_purity": purity})
        print(f"{len(model.subclusters)} sub-clusters, purity {purity:.3f}")
    ft = model.finetuned
    if ft is not None:
        fit = ft.basis_fit or {}
        _, _, scores = cluster_scores(ft, truth)
        metrics = {"ft_ari": scores["ari"], "ft_n_clusters": ft.n_clusters}
        run.params({"ft_penalty": fit.get("penalty")})
        if "heldout_error" not in fit:
            run.metrics(metrics)
            print(f"fine-tuned basis: SVD kept ({fit.get('reason')})")
            return
        for d, dim in enumerate(DIMS):
            metrics[f"ft_heldout_error_{dim}"] = fit["heldout_error"][d]
            metrics[f"svd_heldout_error_{dim}"] = fit["heldout_error_svd"][d]
        run.metrics(metrics)
        print(
            "fine-tuned basis (penalty {}): held-out fleet reconstruction error (dx m, dy m, "
            "dyaw rad) {} vs SVD {}; {} clusters, ARI {:.3f}".format(
                fit.get("penalty"),
                ", ".join(f"{v:.4f}" for v in fit["heldout_error"]),
                ", ".join(f"{v:.4f}" for v in fit["heldout_error_svd"]),
                ft.n_clusters,
                scores["ari"],
            )
        )


@flow(name="recluster", log_prints=True)
def recluster(
    config_path: str,
    fleet: FleetArtifact | None = None,
    parent_run_id: str | None = None,
    init: ClusterArtifact | None = None,
) -> ClusterArtifact:
    """Re-cluster ``fleet``'s experiences (none given: the config's whole current archive, as
    the scheduled deployment does) into a new model version, score it against the hidden
    situations and register it in MLflow (alias ``current``). ``init``: the model re-clustered
    after the wave before (the warm start); the deployment warm-starts from the newest."""
    cfg = load_config(config_path)
    if fleet is None:
        pointer = pointer_path(cfg)
        if not pointer.is_file():
            raise FileNotFoundError(
                f"{pointer} not found: run the pipeline once (`clusterte run {config_path}`) so there is an archive to cluster"
            )
        fleet = load_pointer(pointer)
    with mlflow_run(cfg, "recluster", parent_run_id, sections=("clustering",)) as run:
        model, trace, seconds = recluster_task(
            fleet, cfg.clustering, cfg.deployment_stage_seed, model_store_root(cfg, fleet), init
        )
        run.metrics(
            {
                "n_experiences": model.n_experiences,
                "n_clusters": model.n_clusters,
                "skipped": int(model.skipped),
            }
        )
        if model.skipped:
            print(
                f"model {model.model_dir} was fitted on these {model.n_experiences} "
                "experiences: reused"
            )
            return model
        for rec in trace:
            run.metrics(
                {
                    "log_prob": rec.get("log_prob"),
                    "sweep_clusters": rec.get("n_clusters"),
                    "sweep_seconds": rec.get("seconds"),
                },
                step=int(rec["sweep"]),
            )
        scores = score_clusters(model.model_dir, fleet.ground_truth, model.model_dir / "scores")
        run.metrics({"ari": scores["ari"], "nmi": scores["nmi"], "seconds": seconds})
        run.artifact(model.model_dir / "scores")
        learned = ClusterModel.load(model.model_dir)
        # Each cluster's observation noise is learned from the fleet's data (marginal
        # likelihood); compare with the measured reset-free spread of the conditions stage.
        for c, cluster in enumerate(learned.clusters):
            sd = {
                f"noise_sd_{d}": k.noise_var**0.5
                for d, k in zip(DIMS, cluster.kernels, strict=True)
            }
            run.metrics(sd, step=c)
            print(
                f"cluster {c} (weight {cluster.weight:.2f}): learned noise sd "
                + ", ".join(f"{d} {v:.3f}" for d, v in sd.items())
            )
        log_extensions(run, learned, fleet.ground_truth)
        version = register(run, model, f"clusterte-{cfg.name}-clusters")
        run.tags({"model_version": version})
    print(
        f"model v{model.version}: {model.n_clusters} clusters over {model.n_experiences} experiences; ARI {scores['ari']:.3f}, NMI {scores['nmi']:.3f}; merged: {scores['merged']}"
    )
    return ClusterArtifact(
        model.model_dir,
        model.version,
        False,
        model.n_experiences,
        model.n_clusters,
        {**scores, "registered_version": version},
        model.experiences_hash,
    )
