"""The MLflow alias `current` names the newest complete model version, whatever the order."""

from __future__ import annotations

from pathlib import Path

from mlflow.tracking import MlflowClient

from flows.recluster import CURRENT, register
from flows.tracking import RunLogger, experiment_id, tracking_uri
from tasks.artifacts import ClusterArtifact


def fake_version(store: Path, version: int) -> ClusterArtifact:
    directory = store / f"v{version:04d}"
    directory.mkdir(parents=True)
    (directory / "model.json").write_text("{}")
    return ClusterArtifact(directory, version, False, 10, 2)


def test_alias_goes_to_the_newest_store_version_even_if_registered_last(tmp_path):
    client = MlflowClient(tracking_uri())
    exp = experiment_id(client, "clusterte-registry-test")
    name = "clusterte-registry-test-clusters"
    store = tmp_path / "models" / "abc"
    newer, older = fake_version(store, 2), fake_version(store, 1)
    # Two CLI re-clusterings: the one that claimed v2 registers first, the slower v1 after it.
    for model in (newer, older):
        run = RunLogger(client, client.create_run(exp).info.run_id)
        register(run, model, name)
    current = client.get_model_version_by_alias(name, CURRENT)
    assert current.tags["store_version"] == "2"
    # A new clustering setting (a new store) becomes current at its first version.
    fresh = fake_version(tmp_path / "models" / "def", 1)
    register(RunLogger(client, client.create_run(exp).info.run_id), fresh, name)
    current = client.get_model_version_by_alias(name, CURRENT)
    assert current.tags["store"] == str(fresh.model_dir.parent)
