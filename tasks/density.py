"""Task of the within-world dose-response (issue #30): a cluster model on a nested subset."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import pandas as pd
from prefect import task

from clusterte.adapt.context import AdaptationContext
from clusterte.fleet_subsets import nested_subset
from clusterte.reclustering import cluster_experiences, extend_model, robot_of, robot_seed_keys
from tasks.artifacts import FleetArtifact
from tasks.caching import STAGE_CACHE
from tasks.common import write_json
from tasks.experiences import FIT_RECORD, experiences_digest, read_experiences

if TYPE_CHECKING:
    from clusterte.config import ClusteringConfig


@task(name="density-model", cache_policy=STAGE_CACHE, persist_result=True)
def density_model(
    fleet: FleetArtifact,
    clustering: ClusteringConfig,
    seed: int,
    robots_per_situation: int,
    parts: tuple[str, ...],
    out_dir: Path,
) -> Path:
    """The cluster model fitted on the experiences of the first ``robots_per_situation`` fleet
    robots of each hidden situation (:func:`clusterte.fleet_subsets.nested_subset`; the ground truth
    picks them: evaluation only), with the §5 extensions among ``parts`` (sorted
    :class:`~clusterte.methods.ModelPart` values: what the dose-response's methods read) that
    the clustering enables."""
    experiences, records = read_experiences(fleet)
    truth = pd.read_parquet(fleet.ground_truth).set_index("robot_id")["situation"]
    chosen = set(
        nested_subset(
            [(e[0], robot_of(e[0])) for e in experiences], truth.to_dict(), robots_per_situation
        )
    )
    keep = [e for e in experiences if e[0] in chosen]
    records = records[records["experience_id"].isin(chosen)]
    ctx = AdaptationContext.load(fleet.context.path)
    rep_id = fleet.repertoire.repertoire_id
    model, _ = cluster_experiences(keep, ctx, clustering, seed, repertoire_id=rep_id)
    extend_model(
        model, keep, ctx, clustering, seed, seed_keys=robot_seed_keys(records), parts=parts
    )
    model.save(out_dir)
    record = {"experiences_hash": experiences_digest(records), "n_experiences": len(keep)}
    write_json({**record, "robots_per_situation": robots_per_situation}, Path(out_dir) / FIT_RECORD)
    return Path(out_dir)
