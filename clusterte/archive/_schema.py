"""The archive schema, its error type, the reports of an ingest, and a builder for one experience."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa

SCHEMA = pa.schema(
    [
        pa.field("robot_id", pa.string(), nullable=False),
        pa.field("experience_id", pa.string(), nullable=False),
        pa.field("step", pa.int32(), nullable=False),
        pa.field("policy_id", pa.int32(), nullable=False),
        pa.field("dx", pa.float64(), nullable=False),
        pa.field("dy", pa.float64(), nullable=False),
        pa.field("dyaw", pa.float64(), nullable=False),
        pa.field("start_x", pa.float64(), nullable=False),
        pa.field("start_y", pa.float64(), nullable=False),
        pa.field("start_yaw", pa.float64(), nullable=False),
        pa.field("time", pa.float64(), nullable=False),
        pa.field("upload_batch", pa.string(), nullable=False),
        pa.field("repertoire_id", pa.string(), nullable=False),
    ]
)
COLUMNS: tuple[str, ...] = tuple(SCHEMA.names)
STRING_COLUMNS = ("robot_id", "experience_id", "upload_batch", "repertoire_id")
INT_COLUMNS = ("step", "policy_id")
OUTCOME_COLUMNS = ("dx", "dy", "dyaw")
POSE_COLUMNS = ("start_x", "start_y", "start_yaw")
FLOAT_COLUMNS = (*OUTCOME_COLUMNS, *POSE_COLUMNS, "time")
MANIFEST_NAME = "manifest.json"
MANIFEST_FORMAT = 1


class ArchiveValidationError(ValueError):
    """An upload violates the archive schema or conflicts with archived experiences.

    ``row`` is the 0-based position of the first offending row in the upload (not its index
    label), ``column`` the offending column and ``experience_id`` the experience concerned, when
    they apply.
    """

    def __init__(
        self,
        message: str,
        *,
        row: int | None = None,
        column: str | None = None,
        experience_id: str | None = None,
    ) -> None:
        super().__init__(message)
        self.row = row
        self.column = column
        self.experience_id = experience_id

    def with_prefix(self, prefix: str) -> ArchiveValidationError:
        return ArchiveValidationError(
            f"{prefix}: {self}", row=self.row, column=self.column, experience_id=self.experience_id
        )


@dataclass(frozen=True)
class IngestReport:
    """Outcome of one accepted upload (rejected uploads raise instead)."""

    upload_batch: str
    file: str | None  # name of the part file written, None when nothing was new
    n_rows: int  # rows in the upload
    n_rows_written: int
    added: tuple[str, ...]  # experience ids written, sorted
    skipped: tuple[str, ...]  # experience ids already archived with identical content, sorted

    @property
    def n_added(self) -> int:
        return len(self.added)

    @property
    def n_skipped(self) -> int:
        return len(self.skipped)

    def __str__(self) -> str:
        where = f" -> {self.file}" if self.file else " (nothing written)"
        return (
            f"upload {self.upload_batch!r}: {self.n_rows} rows, {self.n_added} experiences added "
            f"({self.n_rows_written} rows), {self.n_skipped} already archived and skipped{where}"
        )


@dataclass(frozen=True)
class FileSummary:
    """What :func:`validate_file` found in a valid upload file."""

    path: str
    n_rows: int
    n_experiences: int
    n_robots: int
    upload_batch: str
    n_new: int | None = None  # experiences not yet archived (only when an archive was given)
    n_duplicates: int | None = None  # identical experiences already archived

    def __str__(self) -> str:
        s = (
            f"{self.path}: OK, {self.n_rows} rows, {self.n_experiences} experiences from "
            f"{self.n_robots} robots, upload batch {self.upload_batch!r}"
        )
        if self.n_new is not None:
            s += f"; {self.n_new} new, {self.n_duplicates} already archived"
        return s


# --------------------------------------------------------------------------------------------
# Building frames
# --------------------------------------------------------------------------------------------


def experience_frame(
    robot_id: str,
    experience_id: str,
    policy_ids: Sequence[int] | np.ndarray,
    outcomes: np.ndarray,
    start_poses: np.ndarray,
    times: Sequence[float] | np.ndarray,
    upload_batch: str,
    repertoire_id: str,
) -> pd.DataFrame:
    """Build a schema-conforming frame for one experience (steps 0..n-1).

    ``policy_ids`` (n,), ``outcomes`` (n, 3) = (dx, dy, dyaw) in the robot frame at each action's
    start, ``start_poses`` (n, 3) = (x, y, yaw) in the arena, ``times`` (n,). Shapes are checked
    here; values are checked by :func:`validate_frame` when the frame is appended.
    """
    pids = np.asarray(policy_ids)
    n = pids.shape[0] if pids.ndim == 1 else -1
    if n < 0:
        raise ValueError(f"policy_ids must be 1-D, got shape {pids.shape}")
    out = np.asarray(outcomes, dtype=np.float64)
    poses = np.asarray(start_poses, dtype=np.float64)
    if n == 0:  # allow [] for an empty experience
        out = out.reshape(0, 3) if out.size == 0 else out
        poses = poses.reshape(0, 3) if poses.size == 0 else poses
    t = np.asarray(times, dtype=np.float64)
    if out.shape != (n, 3):
        raise ValueError(f"outcomes must have shape ({n}, 3), got {out.shape}")
    if poses.shape != (n, 3):
        raise ValueError(f"start_poses must have shape ({n}, 3), got {poses.shape}")
    if t.shape != (n,):
        raise ValueError(f"times must have shape ({n},), got {t.shape}")
    if n and not np.issubdtype(pids.dtype, np.integer):
        raise ValueError(f"policy_ids must be integers, got dtype {pids.dtype}")
    data: dict[str, Any] = {
        "robot_id": pd.Series([str(robot_id)] * n, dtype=object),
        "experience_id": pd.Series([str(experience_id)] * n, dtype=object),
        "step": np.arange(n, dtype=np.int32),
        "policy_id": pids.astype(np.int32),
        "dx": out[:, 0],
        "dy": out[:, 1],
        "dyaw": out[:, 2],
        "start_x": poses[:, 0],
        "start_y": poses[:, 1],
        "start_yaw": poses[:, 2],
        "time": t,
        "upload_batch": pd.Series([str(upload_batch)] * n, dtype=object),
        "repertoire_id": pd.Series([str(repertoire_id)] * n, dtype=object),
    }
    return pd.DataFrame(data, columns=list(COLUMNS))
