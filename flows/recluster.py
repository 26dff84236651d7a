"""Stage 5: re-cluster every archived experience (Dirichlet process), version and register it.

Runs inside the pipeline and as a scheduled deployment (prefect.yaml): with no new experiences
since the newest model it logs a skip and exits.
"""

from __future__ import annotations

import contextlib
from pathlib import Path

from mlflow.exceptions import MlflowException
from prefect import flow

from clusterte.config import load_config
from flows.tracking import mlflow_run
from tasks.common import read_json, write_json
from tasks.recluster import recluster_task, score_clusters, trace_plot


def pointer_path(cfg) -> Path:
    """Where the pipeline records the current archive and context for scheduled runs."""
    return Path(cfg.output_dir) / f"{cfg.name}-current.json"


def register(run, model_dir: str, name: str) -> str:
    """Log the model directory and register it as a new version; alias 'current' -> newest."""
    run.artifact(model_dir, "cluster_model")
    client = run.client
    with contextlib.suppress(MlflowException):  # already registered
        client.create_registered_model(name)
    source = f"{client.get_run(run.run_id).info.artifact_uri}/cluster_model"
    version = client.create_model_version(name, source, run_id=run.run_id)
    client.set_registered_model_alias(name, "current", version.version)
    return version.version


@flow(name="recluster", log_prints=True)
def recluster(
    config_path: str, fleet: dict | None = None, parent_run_id: str | None = None
) -> dict:
    cfg = load_config(config_path)
    if fleet is None:
        pointer = pointer_path(cfg)
        if not pointer.is_file():
            raise FileNotFoundError(
                f"{pointer} not found: run the pipeline once (`clusterte run {config_path}`) so there is an archive to cluster"
            )
        fleet = read_json(pointer)
    models_root = Path(fleet["archive"]).parent / (Path(fleet["archive"]).name + "-models")
    with mlflow_run(cfg, "recluster", parent_run_id, sections=("clustering",)) as run:
        result = recluster_task(
            config_path,
            fleet["archive"],
            fleet["repertoire_id"],
            fleet["n_policies"],
            fleet["context"],
            str(models_root),
        )
        run.metrics(
            {
                "n_experiences": result["n_experiences"],
                "n_clusters": result["n_clusters"],
                "skipped": int(result["skipped"]),
            }
        )
        if result["skipped"]:
            print(f"no new experiences: model {result['model_dir']} is current")
            return result
        for rec in result["trace"]:
            run.metrics(
                {
                    "log_prob": rec.get("log_prob"),
                    "sweep_clusters": rec.get("n_clusters"),
                    "sweep_seconds": rec.get("seconds"),
                },
                step=int(rec["sweep"]),
            )
        run.artifact(trace_plot(result["trace"], Path(result["model_dir"]) / "trace.png"))
        scores = score_clusters(
            result["model_dir"], fleet["ground_truth"], str(Path(result["model_dir"]) / "scores")
        )
        run.metrics({"ari": scores["ari"], "nmi": scores["nmi"], "seconds": result["seconds"]})
        run.artifact(Path(result["model_dir"]) / "scores")
        version = register(run, result["model_dir"], f"clusterte-{cfg.name}-clusters")
        run.tags({"model_version": version})
    write_json({**fleet, "model_dir": result["model_dir"]}, pointer_path(cfg))
    print(
        f"model v{result['version']}: {result['n_clusters']} clusters over {result['n_experiences']} experiences; ARI {scores['ari']:.3f}, NMI {scores['nmi']:.3f}; merged: {scores['merged']}"
    )
    return {**result, "scores": scores, "registered_version": version}
