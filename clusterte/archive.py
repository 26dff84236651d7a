"""Experience archive: validated, append-only Parquet store of the fleet's adaptation experiences.

One *experience* is one robot's adaptation episode: the sequence of policies it executed and the
outcome measured for each, in step order. The archive stores one row per executed step.

Schema (``SCHEMA``; every column is required and must not contain nulls)
=========================================================================

==============  =======  =====================================================================
column          type     meaning
==============  =======  =====================================================================
robot_id        string   robot that ran the episode; constant within an experience
experience_id   string   unique id of the episode (the archive key); non-empty
step            int32    0-based step index, contiguous per experience: 0, 1, ..., n-1
policy_id       int32    repertoire policy executed at this step, ``0 <= policy_id < K``
dx              float64  outcome: forward displacement in the robot frame at the action's
                         start (metres, finite)
dy              float64  outcome: leftward displacement in that frame (metres, finite)
dyaw            float64  outcome: counter-clockwise yaw change (radians, finite)
start_x         float64  arena pose at the action's start: x (metres, finite)
start_y         float64  arena pose at the action's start: y (metres, finite)
start_yaw       float64  arena pose at the action's start: yaw (radians, finite)
time            float64  time at the action's start: simulated seconds since the episode
                         start for simulated robots, or a unix timestamp (seconds since
                         1970-01-01 UTC) for uploads from real robots (finite)
upload_batch    string   id of the upload that delivered the row; one value per upload
repertoire_id   string   content hash of the repertoire the policy ids refer to; must equal
                         the archive's ``repertoire_id``
==============  =======  =====================================================================

Integer columns are accepted for float64 columns (they are cast); strings, booleans and floats
in integer columns are rejected. Rows may arrive in any order; they are stored and returned
sorted by ``(experience_id, step)``.

On-disk layout (``root/``)
==========================

* ``part-<sha>.parquet``: one file per accepted upload (only the experiences that were new),
  ``<sha>`` is a prefix of the SHA-256 of the file's bytes.
* ``manifest.json``: the commit record. It lists the part files and maps every
  ``experience_id`` to its content hash, upload batch, part file, robot and number of steps.
  Only files listed in the manifest belong to the archive.

An upload is validated completely before anything is written; the whole upload is accepted or
nothing is. The part is written under a temporary name and moved into place with
``os.replace``, then the manifest is rewritten the same way; on any failure the new part is
removed again, so a rejected or failed upload leaves the archive byte-identical. Ingestion is
idempotent: an experience already archived with identical content is skipped; one with the same
id but different content rejects the upload. The content hash covers ``robot_id`` and the
``step, policy_id, dx, dy, dyaw, start_x, start_y, start_yaw, time`` values in step order (not
``upload_batch``), so the same episode re-uploaded in a later batch counts as a duplicate.

The archive assumes a single writer at a time (no file locking).
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

__all__ = [
    "COLUMNS",
    "FLOAT_COLUMNS",
    "INT_COLUMNS",
    "MANIFEST_NAME",
    "OUTCOME_COLUMNS",
    "POSE_COLUMNS",
    "SCHEMA",
    "STRING_COLUMNS",
    "ArchiveValidationError",
    "ExperienceArchive",
    "FileSummary",
    "IngestReport",
    "experience_frame",
    "read_upload",
    "validate_file",
    "validate_frame",
]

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

_INT32_MIN = int(np.iinfo(np.int32).min)
_INT32_MAX = int(np.iinfo(np.int32).max)
# Fixed little-endian, packed record used for the per-experience content hash.
_HASH_RECORD = np.dtype(
    [("step", "<i4"), ("policy_id", "<i4")] + [(c, "<f8") for c in FLOAT_COLUMNS]
)
_PART_PREFIX = "part-"
_PART_SUFFIX = ".parquet"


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


# --------------------------------------------------------------------------------------------
# Validation
# --------------------------------------------------------------------------------------------


@dataclass
class _Validated:
    """A validated upload, normalised and sorted by (experience_id, step)."""

    n_rows: int
    upload_batch: str
    exp_ids: np.ndarray  # (E,) object, sorted experience ids
    starts: np.ndarray  # (E,) first sorted row of each experience
    ends: np.ndarray  # (E,) one past the last sorted row
    robot_of_exp: np.ndarray  # (E,) object
    order: np.ndarray  # (N,) original row position of each sorted row
    exp_codes: np.ndarray  # (N,) sorted experience code per sorted row
    robot_uniques: np.ndarray  # object
    robot_codes: np.ndarray  # (N,) sorted
    arrays: dict[str, np.ndarray]  # sorted numeric columns, schema dtypes
    hashes: list[str] = field(default_factory=list)  # (E,) content hashes

    @property
    def n_experiences(self) -> int:
        return len(self.exp_ids)


def _where(df: pd.DataFrame, row: int) -> str:
    """Human-readable location of an upload row: position, and experience/step when readable."""
    parts = []
    for col in ("experience_id", "step"):
        if col in df.columns:
            try:
                v = df[col].iloc[row]
            except Exception:  # pragma: no cover - defensive
                continue
            if col == "experience_id":
                parts.append(f"experience {v!r}")
            else:
                parts.append(f"step {v}")
    return f"row {row}" + (f" ({', '.join(parts)})" if parts else "")


def _is_string_column(s: pd.Series) -> bool:
    dt = s.dtype
    if isinstance(dt, pd.StringDtype):
        return True
    if pd.api.types.is_object_dtype(dt):
        return pd.api.types.infer_dtype(s, skipna=True) in ("string", "empty")
    return False


def _first_non_string(s: pd.Series) -> int:
    if not pd.api.types.is_object_dtype(s.dtype):
        return 0
    ok = np.fromiter(
        (
            isinstance(v, str) or v is None or v is pd.NA or (isinstance(v, float) and v != v)
            for v in s
        ),
        dtype=bool,
        count=len(s),
    )
    bad = np.flatnonzero(~ok)
    return int(bad[0]) if len(bad) else 0


def _string_codes(df: pd.DataFrame, col: str, sort: bool) -> tuple[np.ndarray, np.ndarray]:
    """Check a string column and factorize it: (codes (N,), uniques (U,) object)."""
    s = df[col]
    if not _is_string_column(s):
        row = _first_non_string(s)
        v = s.iloc[row]
        held = f"{_where(df, row)} holds {v!r}"
        if pd.api.types.is_object_dtype(s.dtype):
            held += f" of type {type(v).__name__}"
        raise ArchiveValidationError(
            f"column {col!r} has dtype {s.dtype} but must be a string column: {held}; convert it "
            f"with df[{col!r}].astype(str)",
            row=row,
            column=col,
        )
    codes, uniques = pd.factorize(s, sort=sort)
    codes = np.asarray(codes)
    uniques = np.asarray(uniques, dtype=object)
    if len(codes) and codes.min() < 0:
        row = int(np.flatnonzero(codes < 0)[0])
        raise ArchiveValidationError(
            f"column {col!r} has a missing value at {_where(df, row)}; every row needs a {col}",
            row=row,
            column=col,
        )
    empty = np.flatnonzero(uniques == "")
    if len(empty):
        row = int(np.flatnonzero(codes == empty[0])[0])
        raise ArchiveValidationError(
            f"column {col!r} is an empty string at {_where(df, row)}; give it a non-empty {col}",
            row=row,
            column=col,
        )
    return codes, uniques


def _check_constant(
    df: pd.DataFrame, col: str, codes: np.ndarray, uniques: np.ndarray, expected: str, why: str
) -> None:
    bad = np.flatnonzero(uniques != expected)
    if len(bad):
        row = int(np.flatnonzero(np.isin(codes, bad))[0])
        raise ArchiveValidationError(
            f"column {col!r} is {uniques[codes[row]]!r} at {_where(df, row)} but must be "
            f"{expected!r} ({why})",
            row=row,
            column=col,
        )


def _int_column(df: pd.DataFrame, col: str) -> np.ndarray:
    s = df[col]
    dt = s.dtype
    if pd.api.types.is_bool_dtype(dt) or not pd.api.types.is_integer_dtype(dt):
        na = np.asarray(s.isna())
        if na.any() and pd.api.types.is_float_dtype(dt):
            row = int(np.flatnonzero(na)[0])
            raise ArchiveValidationError(
                f"column {col!r} has a missing value at {_where(df, row)}; {col} must be an "
                f"int32 on every row",
                row=row,
                column=col,
            )
        raise ArchiveValidationError(
            f"column {col!r} has dtype {dt} but must be an integer column (int32), e.g. "
            f"df[{col!r}].astype('int32'); {_where(df, 0)} holds {s.iloc[0]!r}",
            row=0,
            column=col,
        )
    na = np.asarray(s.isna())
    if na.any():
        row = int(np.flatnonzero(na)[0])
        raise ArchiveValidationError(
            f"column {col!r} has a missing value at {_where(df, row)}; {col} must be an int32 on "
            f"every row",
            row=row,
            column=col,
        )
    arr = np.asarray(s.to_numpy())
    return arr


def _float_column(df: pd.DataFrame, col: str) -> np.ndarray:
    s = df[col]
    dt = s.dtype
    numeric = (pd.api.types.is_float_dtype(dt) or pd.api.types.is_integer_dtype(dt)) and not (
        pd.api.types.is_bool_dtype(dt)
    )
    if not numeric:
        row = 0
        if not pd.api.types.is_bool_dtype(dt):
            coerced = pd.to_numeric(s, errors="coerce")
            bad = np.flatnonzero(np.asarray(coerced.isna() & s.notna()))
            if len(bad):
                row = int(bad[0])
        raise ArchiveValidationError(
            f"column {col!r} has dtype {dt} but must be float64 (integers are accepted and cast; "
            f"strings and booleans are not): {_where(df, row)} holds {s.iloc[row]!r}; convert "
            f"the column with pd.to_numeric(df[{col!r}]).astype('float64')",
            row=row,
            column=col,
        )
    arr = s.to_numpy(dtype=np.float64, na_value=np.nan)
    finite = np.isfinite(arr)
    if not finite.all():
        row = int(np.flatnonzero(~finite)[0])
        what = {
            **dict.fromkeys(OUTCOME_COLUMNS, "outcomes (dx, dy, dyaw)"),
            **dict.fromkeys(POSE_COLUMNS, "start poses (start_x, start_y, start_yaw)"),
            "time": "times",
        }[col]
        v = arr[row]
        kind = "NaN/missing" if np.isnan(v) else f"{v} (infinite)"
        raise ArchiveValidationError(
            f"column {col!r} is {kind} at {_where(df, row)}; {what} must be finite: fix the "
            f"measurement or leave the whole experience out of the upload",
            row=row,
            column=col,
        )
    return arr


def _validate(
    df: pd.DataFrame,
    repertoire_id: str,
    n_policies: int,
    upload_batch: str | None = None,
) -> _Validated:
    if not isinstance(df, pd.DataFrame):
        raise ArchiveValidationError(f"expected a pandas DataFrame, got {type(df).__name__}")
    n = len(df)
    if n == 0:
        raise ArchiveValidationError(
            "the upload is empty (0 rows); an upload must contain at least one experience"
        )
    cols = [str(c) for c in df.columns]
    missing = [c for c in COLUMNS if c not in cols]
    if missing:
        raise ArchiveValidationError(
            f"missing column(s): {missing}; the archive schema requires {list(COLUMNS)} "
            f"(see clusterte.archive.SCHEMA)",
            column=missing[0],
        )
    extra = [c for c in cols if c not in COLUMNS]
    if extra:
        raise ArchiveValidationError(
            f"unexpected column(s): {extra}; the archive schema has exactly {list(COLUMNS)} "
            f"(drop the extra columns; write Parquet files with index=False)",
            column=extra[0],
        )
    if len(set(cols)) != len(cols):
        dup = sorted({c for c in cols if cols.count(c) > 1})
        raise ArchiveValidationError(f"duplicate column name(s): {dup}", column=dup[0])

    # String columns.
    exp_codes, exp_uniques = _string_codes(df, "experience_id", sort=True)
    robot_codes, robot_uniques = _string_codes(df, "robot_id", sort=True)
    rep_codes, rep_uniques = _string_codes(df, "repertoire_id", sort=False)
    batch_codes, batch_uniques = _string_codes(df, "upload_batch", sort=False)
    _check_constant(
        df,
        "repertoire_id",
        rep_codes,
        rep_uniques,
        repertoire_id,
        "the archive's repertoire; policy ids of another repertoire mean different policies",
    )
    if upload_batch is None:
        upload_batch = str(batch_uniques[batch_codes[0]])
        why = f"one upload holds one upload batch; row 0 has {upload_batch!r}"
    else:
        why = "the upload batch being ingested"
    _check_constant(df, "upload_batch", batch_codes, batch_uniques, upload_batch, why)

    # Integer columns.
    step = _int_column(df, "step")
    policy = _int_column(df, "policy_id")
    neg = np.flatnonzero(policy < 0)
    if len(neg):
        row = int(neg[0])
        raise ArchiveValidationError(
            f"column 'policy_id' is negative ({policy[row]}) at {_where(df, row)}; policy ids are "
            f"repertoire rows 0..{n_policies - 1}",
            row=row,
            column="policy_id",
        )
    big = np.flatnonzero(policy >= n_policies)
    if len(big):
        row = int(big[0])
        raise ArchiveValidationError(
            f"column 'policy_id' is {policy[row]} at {_where(df, row)}, out of range: the "
            f"repertoire has n_policies={n_policies}, so valid ids are 0..{n_policies - 1}",
            row=row,
            column="policy_id",
        )
    negs = np.flatnonzero(step < 0)
    if len(negs):
        row = int(negs[0])
        raise ArchiveValidationError(
            f"column 'step' is negative ({step[row]}) at {_where(df, row)}; steps are 0-based and "
            f"contiguous within each experience",
            row=row,
            column="step",
        )
    bigs = np.flatnonzero(step > _INT32_MAX)
    if len(bigs):
        row = int(bigs[0])
        raise ArchiveValidationError(
            f"column 'step' is {step[row]} at {_where(df, row)}, beyond the int32 range",
            row=row,
            column="step",
        )
    step = step.astype(np.int32, copy=False)
    policy = policy.astype(np.int32, copy=False)

    # Float columns.
    floats = {c: _float_column(df, c) for c in FLOAT_COLUMNS}

    # Steps: sort by (experience, step); within each experience the k-th row must be step k.
    key = exp_codes.astype(np.int64) * (int(step.max()) + 1) + step
    if n == 1 or bool((key[1:] > key[:-1]).all()):  # already sorted (the usual case): no copy
        order = np.arange(n)

        def take(a: np.ndarray) -> np.ndarray:
            return a

    else:
        order = np.argsort(key, kind="stable")

        def take(a: np.ndarray) -> np.ndarray:
            return a[order]

    codes_s = take(exp_codes)
    step_s = take(step)
    is_start = np.empty(n, dtype=bool)
    is_start[0] = True
    np.not_equal(codes_s[1:], codes_s[:-1], out=is_start[1:])
    starts = np.flatnonzero(is_start)
    group = np.cumsum(is_start) - 1
    expected = np.arange(n) - starts[group]
    wrong = np.flatnonzero(step_s != expected)
    if len(wrong):
        i = int(wrong[0])
        row = int(order[i])
        eid = exp_uniques[codes_s[i]]
        e = int(expected[i])
        if i > 0 and not is_start[i] and step_s[i] == step_s[i - 1]:
            raise ArchiveValidationError(
                f"experience {eid!r} has step {step_s[i]} twice (rows {int(order[i - 1])} and "
                f"{row}); each step 0..n-1 must appear exactly once: drop the duplicate row or "
                f"give the episode's rows distinct steps",
                row=row,
                column="step",
                experience_id=eid,
            )
        raise ArchiveValidationError(
            f"experience {eid!r} has a gap in its steps: expected step {e} but the next step is "
            f"{step_s[i]} at {_where(df, row)}; steps must run 0, 1, ..., n-1 without gaps: "
            f"upload the missing step or renumber the experience",
            row=row,
            column="step",
            experience_id=eid,
        )
    ends = np.append(starts[1:], n)

    # One robot per experience.
    rob_s = take(robot_codes)
    rmin = np.minimum.reduceat(rob_s, starts)
    rmax = np.maximum.reduceat(rob_s, starts)
    mixed = np.flatnonzero(rmin != rmax)
    if len(mixed):
        g = int(mixed[0])
        seg = rob_s[starts[g] : ends[g]]
        j = int(np.flatnonzero(seg != seg[0])[0]) + int(starts[g])
        row = int(order[j])
        eid = exp_uniques[codes_s[j]]
        raise ArchiveValidationError(
            f"experience {eid!r} mixes robots: {_where(df, row)} has robot_id "
            f"{robot_uniques[rob_s[j]]!r} but its step 0 has {robot_uniques[seg[0]]!r}; an "
            f"experience is one robot's episode",
            row=row,
            column="robot_id",
            experience_id=eid,
        )

    arrays: dict[str, np.ndarray] = {"step": step_s, "policy_id": take(policy)}
    for c, a in floats.items():
        arrays[c] = take(a)
    return _Validated(
        n_rows=n,
        upload_batch=str(upload_batch),
        exp_ids=exp_uniques[codes_s[starts]],
        starts=starts,
        ends=ends,
        robot_of_exp=robot_uniques[rob_s[starts]],
        order=order,
        exp_codes=codes_s,
        robot_uniques=robot_uniques,
        robot_codes=rob_s,
        arrays=arrays,
    )


def _content_hashes(v: _Validated) -> list[str]:
    """Content hash per experience: robot_id + packed step records, in step order."""
    rec = np.empty(v.n_rows, dtype=_HASH_RECORD)
    for name in _HASH_RECORD.names:
        rec[name] = v.arrays[name]
    buf = memoryview(rec.view(np.uint8))
    size = _HASH_RECORD.itemsize
    out = []
    blake2b = hashlib.blake2b
    robots = [str(r).encode() for r in v.robot_of_exp]
    for robot, a, b in zip(robots, v.starts.tolist(), v.ends.tolist(), strict=True):
        h = blake2b(robot, digest_size=16)
        h.update(b"\x00")
        h.update(buf[a * size : b * size])
        out.append(h.hexdigest())
    return out


def validate_frame(
    df: pd.DataFrame, repertoire_id: str, n_policies: int, *, upload_batch: str | None = None
) -> None:
    """Raise :class:`ArchiveValidationError` unless ``df`` is a valid upload.

    Checks columns, dtypes, nulls, finiteness of outcomes/poses/times, the policy-id range
    ``0 <= policy_id < n_policies``, contiguous 0-based steps per experience, one robot per
    experience, the repertoire id, and a single upload batch (equal to ``upload_batch`` when
    given). Fully vectorised. Conflicts with archived experiences are checked by
    :meth:`ExperienceArchive.append`. Rows are named by 0-based position in ``df``.
    """
    _validate(df, repertoire_id, n_policies, upload_batch)


def read_upload(path: str | os.PathLike[str]) -> pd.DataFrame:
    """Read an upload file into a DataFrame, with a clear error for missing/empty/non-Parquet."""
    p = Path(path)
    if not p.exists():
        raise ArchiveValidationError(f"{p}: no such file")
    if not p.is_file():
        raise ArchiveValidationError(f"{p}: not a regular file")
    size = p.stat().st_size
    if size == 0:
        raise ArchiveValidationError(f"{p}: empty file (0 bytes); nothing to ingest")
    with p.open("rb") as f:
        head = f.read(4)
        f.seek(max(size - 4, 0))
        tail = f.read(4)
    if size < 12 or head != b"PAR1" or tail != b"PAR1":
        raise ArchiveValidationError(
            f"{p}: not a Parquet file (no PAR1 magic bytes); uploads must be Parquet files "
            f"written with DataFrame.to_parquet(path, index=False) or pyarrow.parquet.write_table"
        )
    try:
        table = pq.read_table(p)
    except (pa.ArrowException, OSError, ValueError) as e:
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise ArchiveValidationError(
            f"{p}: unreadable Parquet file ({msg}); re-export it with DataFrame.to_parquet"
        ) from None
    if table.num_rows == 0:
        raise ArchiveValidationError(f"{p}: empty file (0 rows); nothing to ingest")
    try:
        return table.to_pandas()
    except (pa.ArrowException, ValueError, TypeError) as e:
        raise ArchiveValidationError(
            f"{p}: Parquet file has columns that cannot be read as a table ({e})"
        ) from None


def validate_file(
    path: str | os.PathLike[str],
    repertoire_id: str,
    n_policies: int,
    *,
    upload_batch: str | None = None,
    archive: ExperienceArchive | None = None,
) -> FileSummary:
    """Validate an upload file (for ``clusterte archive validate FILE``) without writing anything.

    Raises :class:`ArchiveValidationError` (message prefixed with the path). With ``archive``, also
    checks for experiences already archived with different content.
    """
    p = Path(path)
    df = read_upload(p)
    try:
        v = _validate(df, repertoire_id, n_policies, upload_batch)
        n_new = n_dup = None
        if archive is not None:
            v.hashes = _content_hashes(v)
            new, dup = archive._classify(v)
            n_new, n_dup = int(new.sum()), int(dup.sum())
    except ArchiveValidationError as e:
        raise e.with_prefix(str(p)) from None
    return FileSummary(
        path=str(p),
        n_rows=v.n_rows,
        n_experiences=v.n_experiences,
        n_robots=len(np.unique(v.robot_codes)),
        upload_batch=v.upload_batch,
        n_new=n_new,
        n_duplicates=n_dup,
    )


# --------------------------------------------------------------------------------------------
# The archive
# --------------------------------------------------------------------------------------------


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds")


def _sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:  # pragma: no cover - platform dependent
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover
        pass
    finally:
        os.close(fd)


def _write_manifest(root: Path, manifest: dict[str, Any]) -> None:
    """Atomically replace ``root/manifest.json`` (temp file + fsync + os.replace)."""
    fd, tmp = tempfile.mkstemp(dir=root, prefix=".manifest-", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            # json.dumps uses the C encoder (json.dump does not): ~10x faster on big manifests.
            f.write(json.dumps(manifest, separators=(",", ":"), sort_keys=True))
            f.write("\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, root / MANIFEST_NAME)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    _fsync_dir(root)


class ExperienceArchive:
    """Append-only Parquet archive of experiences for one repertoire (see the module docstring).

    ``root`` is created on the first accepted upload. Opening an existing archive built for a
    different repertoire (or repertoire size) raises ``ValueError``.
    """

    def __init__(self, root: str | os.PathLike[str], repertoire_id: str, n_policies: int) -> None:
        self.root = Path(root)
        self.repertoire_id = str(repertoire_id)
        if int(n_policies) <= 0:
            raise ValueError(f"n_policies must be positive, got {n_policies}")
        self.n_policies = int(n_policies)
        self._cache: tuple[tuple[int, int, int], dict[str, Any]] | None = None
        m = self._manifest()
        if m["repertoire_id"] != self.repertoire_id or m["n_policies"] != self.n_policies:
            raise ValueError(
                f"archive at {self.root} holds experiences for repertoire "
                f"{m['repertoire_id']!r} with {m['n_policies']} policies, not "
                f"{self.repertoire_id!r} with {self.n_policies}; open it with the matching "
                f"repertoire or use another root"
            )

    def __repr__(self) -> str:
        return (
            f"ExperienceArchive({str(self.root)!r}, repertoire_id={self.repertoire_id!r}, "
            f"n_policies={self.n_policies}, n_experiences={self.n_experiences})"
        )

    # -- manifest ------------------------------------------------------------------------------

    def _empty_manifest(self) -> dict[str, Any]:
        return {
            "format": MANIFEST_FORMAT,
            "repertoire_id": self.repertoire_id,
            "n_policies": self.n_policies,
            "parts": [],
            "experiences": {},
        }

    def _manifest(self) -> dict[str, Any]:
        path = self.root / MANIFEST_NAME
        try:
            st = path.stat()
        except FileNotFoundError:
            self._cache = None
            return self._empty_manifest()
        key = (st.st_ino, st.st_mtime_ns, st.st_size)
        if self._cache is not None and self._cache[0] == key:
            return self._cache[1]
        try:
            m = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as e:
            raise ValueError(f"corrupt archive manifest {path}: {e}") from None
        if m.get("format") != MANIFEST_FORMAT:
            raise ValueError(f"unsupported archive manifest format {m.get('format')!r} in {path}")
        self._cache = (key, m)
        return m

    def _part_paths(self) -> list[Path]:
        return [self.root / p["file"] for p in self._manifest()["parts"]]

    # -- ingest --------------------------------------------------------------------------------

    def _classify(self, v: _Validated) -> tuple[np.ndarray, np.ndarray]:
        """(is_new (E,), is_identical_duplicate (E,)); raises on a conflicting duplicate."""
        known = self._manifest()["experiences"]
        new = np.ones(v.n_experiences, dtype=bool)
        for g, (eid, h) in enumerate(zip(v.exp_ids.tolist(), v.hashes, strict=True)):
            entry = known.get(eid)
            if entry is None:
                continue
            if entry["hash"] != h:
                raise self._conflict(v, g, entry)
            new[g] = False
        return new, ~new

    def _conflict(self, v: _Validated, g: int, entry: dict[str, Any]) -> ArchiveValidationError:
        eid = str(v.exp_ids[g])
        a, b = int(v.starts[g]), int(v.ends[g])
        rows = np.sort(v.order[a:b])
        where = f"rows {int(rows[0])}..{int(rows[-1])}" if len(rows) > 1 else f"row {int(rows[0])}"
        detail = "content differs"
        row: int | None = int(v.order[a])
        column: str | None = None
        try:
            old = pq.read_table(
                self.root / entry["file"], filters=[("experience_id", "==", eid)]
            ).sort_by("step")
            if old.num_rows != b - a:
                detail = f"archived has {old.num_rows} steps, the upload has {b - a}"
                column = "step"
            elif old.column("robot_id")[0].as_py() != v.robot_of_exp[g]:
                detail = (
                    f"robot_id differs (archived {old.column('robot_id')[0].as_py()!r}, uploaded "
                    f"{v.robot_of_exp[g]!r})"
                )
                column = "robot_id"
            else:
                for c in _HASH_RECORD.names:
                    o = old.column(c).to_numpy()
                    u = v.arrays[c][a:b]
                    ob = np.ascontiguousarray(o, dtype=u.dtype).view(np.uint8).reshape(len(o), -1)
                    ub = np.ascontiguousarray(u).view(np.uint8).reshape(len(u), -1)
                    diff = np.flatnonzero((ob != ub).any(axis=1))
                    if len(diff):
                        k = int(diff[0])
                        row, column = int(v.order[a + k]), c
                        detail = f"first difference at step {k}, column {c!r}: archived {o[k].item()!r}, uploaded {u[k].item()!r}"
                        break
        except Exception:  # pragma: no cover - best-effort detail only
            pass
        return ArchiveValidationError(
            f"experience {eid!r} ({where} of the upload) is already archived (upload batch "
            f"{entry['upload_batch']!r}, file {entry['file']}) with different content: {detail}. "
            f"Archived experiences are immutable: give the new episode a new experience_id, or "
            f"re-upload exactly the archived data",
            row=row,
            column=column,
            experience_id=eid,
        )

    def append(self, df: pd.DataFrame, upload_batch: str) -> IngestReport:
        """Validate ``df`` and add its new experiences as one part file (all or nothing).

        Every row's ``upload_batch`` must equal ``upload_batch``. Experiences already archived with
        identical content are skipped (reported in ``skipped``); a different content under an
        archived experience_id rejects the whole upload. Raises :class:`ArchiveValidationError`;
        on any error the archive is left byte-identical.
        """
        v = _validate(df, self.repertoire_id, self.n_policies, str(upload_batch))
        return self._ingest(v)

    def ingest_file(
        self, path: str | os.PathLike[str], upload_batch: str | None = None
    ) -> IngestReport:
        """Validate and ingest a Parquet upload file (all or nothing, see :meth:`append`).

        ``upload_batch`` defaults to the file's (single) ``upload_batch`` value. Errors are
        :class:`ArchiveValidationError` with the path as a message prefix.
        """
        p = Path(path)
        df = read_upload(p)
        try:
            v = _validate(df, self.repertoire_id, self.n_policies, upload_batch)
            return self._ingest(v)
        except ArchiveValidationError as e:
            raise e.with_prefix(str(p)) from None

    def _ingest(self, v: _Validated) -> IngestReport:
        v.hashes = _content_hashes(v)
        is_new, _ = self._classify(v)
        added = tuple(v.exp_ids[is_new].tolist())
        skipped = tuple(v.exp_ids[~is_new].tolist())
        if not added:
            return IngestReport(v.upload_batch, None, v.n_rows, 0, added, skipped)

        sizes = v.ends - v.starts
        keep = np.repeat(is_new, sizes)
        n_keep = int(keep.sum())
        cols: dict[str, pa.Array] = {}
        exp_dict = pa.array(v.exp_ids[is_new], type=pa.string())
        new_code = np.cumsum(is_new) - 1  # experience group -> index among new experiences
        group = np.repeat(np.arange(v.n_experiences), sizes)
        cols["robot_id"] = pc.take(
            pa.array(v.robot_uniques, type=pa.string()), pa.array(v.robot_codes[keep])
        )
        cols["experience_id"] = pc.take(exp_dict, pa.array(new_code[group[keep]]))
        for c in ("step", "policy_id", *FLOAT_COLUMNS):
            cols[c] = pa.array(v.arrays[c][keep], type=SCHEMA.field(c).type)
        cols["upload_batch"] = pa.repeat(pa.scalar(v.upload_batch, pa.string()), n_keep)
        cols["repertoire_id"] = pa.repeat(pa.scalar(self.repertoire_id, pa.string()), n_keep)
        table = pa.Table.from_arrays([cols[c] for c in COLUMNS], schema=SCHEMA)

        manifest = self._manifest()
        self.root.mkdir(parents=True, exist_ok=True)
        fd, tmp_name = tempfile.mkstemp(dir=self.root, prefix=".part-", suffix=".tmp")
        os.close(fd)
        tmp = Path(tmp_name)
        final: Path | None = None
        try:
            pq.write_table(table, tmp, compression="zstd")
            with tmp.open("rb+") as f:
                os.fsync(f.fileno())
            digest = _sha256_file(tmp)
            final = self.root / f"{_PART_PREFIX}{digest[:32]}{_PART_SUFFIX}"
            if final.exists():  # pragma: no cover - would need a byte-identical new part
                raise ArchiveValidationError(f"part file {final.name} already exists")
            os.replace(tmp, final)
            part = {
                "file": final.name,
                "upload_batch": v.upload_batch,
                "n_rows": n_keep,
                "n_experiences": len(added),
                "sha256": digest,
                "ingested_at": _now(),
            }
            experiences = dict(manifest["experiences"])
            for g in np.flatnonzero(is_new).tolist():
                experiences[str(v.exp_ids[g])] = {
                    "hash": v.hashes[g],
                    "upload_batch": v.upload_batch,
                    "file": final.name,
                    "robot_id": str(v.robot_of_exp[g]),
                    "n_steps": int(sizes[g]),
                }
            new_manifest = {
                **manifest,
                "parts": [*manifest["parts"], part],
                "experiences": experiences,
            }
            _write_manifest(self.root, new_manifest)
        except BaseException:
            tmp.unlink(missing_ok=True)
            if final is not None:
                final.unlink(missing_ok=True)
            raise
        return IngestReport(v.upload_batch, final.name, v.n_rows, n_keep, added, skipped)

    # -- reading -------------------------------------------------------------------------------

    def _table(self, columns: Iterable[str] | None = None) -> pa.Table:
        cols = list(COLUMNS) if columns is None else list(columns)
        unknown = [c for c in cols if c not in COLUMNS]
        if unknown:
            raise ValueError(f"unknown column(s) {unknown}; the archive has {list(COLUMNS)}")
        need = list(dict.fromkeys([*cols, "experience_id", "step"]))
        paths = self._part_paths()
        if not paths:
            table = SCHEMA.empty_table().select(need)
        else:
            table = pa.concat_tables([pq.read_table(p, columns=need) for p in paths])
            if len(paths) > 1:
                table = table.sort_by([("experience_id", "ascending"), ("step", "ascending")])
        return table.select(cols)

    def read(self, columns: Iterable[str] | None = None) -> pd.DataFrame:
        """All archived rows (or only ``columns``), sorted by (experience_id, step)."""
        return self._table(columns).to_pandas()

    def experiences(self) -> list[tuple[str, np.ndarray, np.ndarray]]:
        """``[(experience_id, policy_ids (n,) int64, outcomes (n, 3) float64)]`` in step order.

        Sorted by experience_id. The arrays are views into one contiguous block per call.
        """
        t = self._table(["experience_id", "policy_id", *OUTCOME_COLUMNS]).combine_chunks()
        n = t.num_rows
        if n == 0:
            return []
        eid = t.column("experience_id")
        change = pc.not_equal(eid.slice(1), eid.slice(0, n - 1)).to_numpy(zero_copy_only=False)
        bounds = np.flatnonzero(change) + 1
        starts = np.concatenate([[0], bounds])
        ids = pc.take(eid, pa.array(starts)).to_pylist()
        pids = t.column("policy_id").to_numpy().astype(np.int64)
        outcomes = np.column_stack([t.column(c).to_numpy() for c in OUTCOME_COLUMNS])
        return list(zip(ids, np.split(pids, bounds), np.split(outcomes, bounds), strict=True))

    @property
    def n_experiences(self) -> int:
        return len(self._manifest()["experiences"])

    def experience_ids(self) -> list[str]:
        return sorted(self._manifest()["experiences"])

    def stats(self) -> dict[str, Any]:
        """Summary from the manifest (no data files are read)."""
        m = self._manifest()
        parts = m["parts"]
        batches: dict[str, dict[str, int]] = {}
        for p in parts:
            b = batches.setdefault(
                p["upload_batch"], {"n_rows": 0, "n_experiences": 0, "n_files": 0}
            )
            b["n_rows"] += p["n_rows"]
            b["n_experiences"] += p["n_experiences"]
            b["n_files"] += 1
        last = parts[-1] if parts else None
        return {
            "repertoire_id": m["repertoire_id"],
            "n_policies": m["n_policies"],
            "n_rows": sum(p["n_rows"] for p in parts),
            "n_experiences": len(m["experiences"]),
            "n_robots": len({e["robot_id"] for e in m["experiences"].values()}),
            "n_files": len(parts),
            "upload_batches": batches,
            "last_upload": None
            if last is None
            else {
                "upload_batch": last["upload_batch"],
                "file": last["file"],
                "ingested_at": last["ingested_at"],
                "n_rows": last["n_rows"],
                "n_experiences": last["n_experiences"],
            },
        }

    def checksum(self) -> str:
        """SHA-256 over the names and bytes of every file under ``root`` (stray files included)."""
        h = hashlib.sha256()
        if self.root.is_dir():
            for p in sorted(q for q in self.root.rglob("*") if q.is_file()):
                h.update(str(p.relative_to(self.root)).encode())
                h.update(b"\x00")
                h.update(_sha256_file(p).encode())
                h.update(b"\x00")
        return h.hexdigest()
