"""MLflow plumbing for flows: one run per flow run, logged through an explicit run id."""

from __future__ import annotations

import math
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import mlflow
from mlflow.tracking import MlflowClient

from clusterte.config import ExperimentConfig


def tracking_uri() -> str:
    """``MLFLOW_TRACKING_URI`` or the project's store ``sqlite:///mlruns/mlflow.db``."""
    uri = os.environ.get("MLFLOW_TRACKING_URI")
    if uri:
        return uri
    Path("mlruns").mkdir(exist_ok=True)
    return f"sqlite:///{Path('mlruns').resolve() / 'mlflow.db'}"


def artifact_root() -> str:
    base = os.environ.get("CLUSTERTE_ARTIFACT_ROOT") or str(Path("mlruns").resolve() / "artifacts")
    return Path(base).resolve().as_uri()


def experiment_id(client: MlflowClient, name: str) -> str:
    exp = client.get_experiment_by_name(name)
    if exp is not None:
        return exp.experiment_id
    return client.create_experiment(name, artifact_location=f"{artifact_root()}/{name}")


class RunLogger:
    """Thin wrapper: every call names the run id explicitly (safe under threads and caching)."""

    def __init__(self, client: MlflowClient, run_id: str):
        self.client, self.run_id = client, run_id

    def params(self, params: dict) -> None:
        for k, v in params.items():
            self.client.log_param(self.run_id, k, str(v)[:6000])

    def metrics(self, values: dict, step: int | None = None) -> None:
        for k, v in values.items():
            if v is not None and isinstance(v, int | float) and math.isfinite(float(v)):
                self.client.log_metric(self.run_id, k, float(v), step=step or 0)

    def artifact(self, path: Path | str, subdir: str | None = None) -> None:
        path = Path(path)
        if path.is_dir():
            self.client.log_artifacts(self.run_id, str(path), subdir)
        elif path.exists():
            self.client.log_artifact(self.run_id, str(path), subdir)

    def tags(self, tags: dict) -> None:
        for k, v in tags.items():
            self.client.set_tag(self.run_id, k, str(v))


def flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten(v, key + "."))
        else:
            out[key] = v
    return out


@contextmanager
def mlflow_run(
    cfg: ExperimentConfig,
    stage: str,
    parent_run_id: str | None = None,
    sections: tuple[str, ...] = (),
) -> Iterator[RunLogger]:
    """Open a run in the experiment named after the config; nested under ``parent_run_id``."""
    mlflow.set_tracking_uri(tracking_uri())
    client = MlflowClient(tracking_uri())
    tags = {"stage": stage, "config": cfg.name}
    if parent_run_id:
        tags["mlflow.parentRunId"] = parent_run_id
    run = client.create_run(
        experiment_id(client, f"clusterte-{cfg.name}"), run_name=stage, tags=tags
    )
    log = RunLogger(client, run.info.run_id)
    dumped = cfg.model_dump(mode="json")
    log.params(
        flatten(
            {s: dumped[s] for s in sections} if sections else {"seed": cfg.seed, "name": cfg.name}
        )
    )
    status = "FAILED"
    try:
        yield log
        status = "FINISHED"
    finally:
        client.set_terminated(run.info.run_id, status)
