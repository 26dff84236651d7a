"""The fleet's archived experiences as the fitting tasks read them, and a model's fit record.

Shared by the re-clustering and the evaluation's and dose-response's model fits; imports no
report code, so that a change of a table or a plot moves no fitted model's cache key.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pandas as pd

from clusterte.archive import ExperienceArchive
from clusterte.reclustering import robot_order
from tasks.artifacts import FleetArtifact

__all__ = ["FIT_RECORD", "experiences_digest", "fit_record", "open_archive", "read_experiences"]

FIT_RECORD = "fit.json"
"""In a model directory: what the model was fitted on (experience count and content hash)."""


def open_archive(fleet: FleetArtifact) -> ExperienceArchive:
    return ExperienceArchive(
        fleet.archive_root, fleet.repertoire.repertoire_id, fleet.repertoire.n_policies
    )


def read_experiences(
    fleet: FleetArtifact,
) -> tuple[list[tuple[str, np.ndarray, np.ndarray]], pd.DataFrame]:
    """The experiences ``fleet`` names (all archived ones if it names none), in robot order.

    Returns
    -------
    experiences : ``[(experience_id, policy_ids (n,), outcomes (n, 3))]`` sorted by (robot id,
        ordinal), see :func:`clusterte.reclustering.robot_order`.
    records : their archive records (experience_id, robot_id, upload_batch, hash, n_steps,
        ordinal), see :meth:`clusterte.archive.ExperienceArchive.records`.
    """
    archive = open_archive(fleet)
    records = archive.records()
    ids = fleet.experience_ids
    if ids is not None:
        records = records[records["experience_id"].isin(set(ids))].reset_index(drop=True)
    experiences = archive.experiences(ids)
    return robot_order(experiences, records), records


def experiences_digest(records: pd.DataFrame) -> str:
    """Content hash of a set of archived experiences (their ids and content hashes)."""
    pairs = sorted(zip(records["experience_id"], records["hash"], strict=True))
    return hashlib.sha256(json.dumps(pairs).encode()).hexdigest()[:16]


def fit_record(model_dir: Path) -> dict:
    """What the model in ``model_dir`` was fitted on (``{}`` for a model from before records)."""
    path = Path(model_dir) / FIT_RECORD
    return json.loads(path.read_text()) if path.is_file() else {}
