"""Task of the re-clustering stage: Gibbs sampling into a new model version (its scores and
plots: :mod:`tasks.report`)."""

from __future__ import annotations

import hashlib
import json
import time
from pathlib import Path
from typing import TYPE_CHECKING

import pandas as pd
from prefect import get_run_logger, task

from clusterte.adapt.context import AdaptationContext
from clusterte.model_store import ModelStore
from clusterte.priors import ClusterModel
from clusterte.reclustering import cluster_experiences, extend_model, robot_seed_keys
from tasks.artifacts import MODEL_TRACE, ClusterArtifact, FleetArtifact
from tasks.common import write_json, write_parquet
from tasks.experiences import FIT_RECORD, experiences_digest, fit_record, read_experiences

if TYPE_CHECKING:
    from clusterte.config import ClusteringConfig


def _key_of(model_dir: Path | None) -> str | None:
    if model_dir is None:
        return None
    return fit_record(model_dir).get("fit_key") or Path(model_dir).name


def _log_extensions(logger, model: ClusterModel) -> None:
    """What the seed's §5 extensions fitted: the fine-tuned basis and the sub-clusters."""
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


@task(name="gibbs-recluster")
def recluster_task(
    fleet: FleetArtifact,
    clustering: ClusteringConfig,
    seed: int,
    store_root: Path,
    init: ClusterArtifact | None = None,
) -> tuple[ClusterArtifact, list[dict], float]:
    """Cluster ``fleet``'s experiences into a version of the store at ``store_root``.

    A fleet wave of the pipeline names its experiences (those of the waves up to it): the model
    is a function of them and of ``init`` (the model re-clustered after the wave before, the
    warm start), and a version fitted on exactly these is reused. A fleet that names none (the
    scheduled deployment) takes the whole archive, warm-starts from the store's newest model and
    skips (returns that model) if no experience arrived since. A store holds the models of one
    archive and one clustering setting, so a changed setting starts a new store.
    """
    logger = get_run_logger()
    store = ModelStore(store_root)
    experiences, records = read_experiences(fleet)
    if not experiences:
        raise ValueError(
            f"the archive {fleet.archive_root} holds no experiences: deploy the fleet first"
        )
    ids = [e[0] for e in experiences]
    digest = experiences_digest(records)
    whole_archive = fleet.experience_ids is None
    previous_dir = store.latest() if whole_archive else (init.model_dir if init else None)
    previous = ClusterModel.load(previous_dir) if previous_dir else None
    fit_key = hashlib.sha256(json.dumps([digest, _key_of(previous_dir)]).encode()).hexdigest()[:16]
    found = store.find(fit_key)
    unchanged = previous is not None and set(previous.experience_ids) == set(ids)
    if found is None and whole_archive and unchanged:
        found = store.version_of(previous_dir), previous_dir
    if found is not None:
        version, model_dir = found
        logger.info("model %s was fitted on these %d experiences: reused", model_dir, len(ids))
        artifact = ClusterArtifact(
            model_dir,
            version,
            True,
            len(ids),
            ClusterModel.load(model_dir).n_clusters,
            experiences_hash=fit_record(model_dir).get("experiences_hash", ""),
        )
        return artifact, [], 0.0
    ctx = AdaptationContext.load(fleet.context.path)
    seed_keys = robot_seed_keys(records)
    t0 = time.perf_counter()

    def progress(rec: dict) -> None:
        logger.info(
            "sweep %s: %s clusters, log p = %.1f, %.2f s",
            rec.get("sweep"),
            rec.get("n_clusters"),
            rec.get("log_prob", float("nan")),
            rec.get("seconds", float("nan")),
        )

    inputs = (experiences, ctx, clustering, seed)
    model, trace = cluster_experiences(
        *inputs,
        init=previous,
        progress=progress,
        repertoire_id=fleet.repertoire.repertoire_id,
        feature_spec={"kind": ctx.features_kind},
    )
    extend_model(model, *inputs, init=previous, progress=progress, seed_keys=seed_keys)
    _log_extensions(logger, model)
    record = {
        "fit_key": fit_key,
        "experiences_hash": digest,
        "n_experiences": len(ids),
        "init": None if previous_dir is None else Path(previous_dir).name,
        "scope": "archive" if whole_archive else "fleet waves",
    }

    def write(directory: Path) -> None:
        model.save(directory)
        write_parquet(pd.DataFrame(trace), directory / MODEL_TRACE)
        write_json(record, directory / FIT_RECORD)

    version, out = store.save(write, key=fit_key)
    seconds = time.perf_counter() - t0
    scalar_trace = [
        {k: v for k, v in t.items() if isinstance(v, int | float | str | None)} for t in trace
    ]
    artifact = ClusterArtifact(
        out, version, False, len(ids), model.n_clusters, experiences_hash=digest
    )
    return artifact, scalar_trace, seconds
