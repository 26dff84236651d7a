"""Validation of an upload: schema, dtypes, finiteness, ids, steps, and physical plausibility."""

from __future__ import annotations

import hashlib
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from clusterte.archive._bounds import YAW_LIMIT, OutcomeBounds
from clusterte.archive._schema import (
    COLUMNS,
    FLOAT_COLUMNS,
    OUTCOME_COLUMNS,
    POSE_COLUMNS,
    ArchiveValidationError,
)

_INT32_MAX = int(np.iinfo(np.int32).max)
# Fixed little-endian, packed record used for the per-experience content hash.
_HASH_RECORD = np.dtype(
    [("step", "<i4"), ("policy_id", "<i4")] + [(c, "<f8") for c in FLOAT_COLUMNS]
)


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


def _check_columns(df: pd.DataFrame) -> int:
    """Check that ``df`` is a non-empty DataFrame with exactly the schema's columns; its rows."""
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
    return n


def _check_repertoire_and_batch(
    df: pd.DataFrame,
    repertoire_id: str,
    upload_batch: str | None,
    rep: tuple[np.ndarray, np.ndarray],
    batch: tuple[np.ndarray, np.ndarray],
) -> str:
    """Check the constant repertoire id and upload batch (codes, uniques); the upload batch."""
    rep_codes, rep_uniques = rep
    batch_codes, batch_uniques = batch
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
    return upload_batch


def _check_policy_range(df: pd.DataFrame, policy: np.ndarray, n_policies: int) -> None:
    """Raise unless every policy id lies in ``0..n_policies - 1``."""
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


def _check_step_range(df: pd.DataFrame, step: np.ndarray) -> None:
    """Raise unless every step is non-negative and within the int32 range."""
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


def _step_and_policy(df: pd.DataFrame, n_policies: int) -> tuple[np.ndarray, np.ndarray]:
    """The checked ``step`` and ``policy_id`` columns, as int32 (step, policy)."""
    step = _int_column(df, "step")
    policy = _int_column(df, "policy_id")
    _check_policy_range(df, policy, n_policies)
    _check_step_range(df, step)
    return step.astype(np.int32, copy=False), policy.astype(np.int32, copy=False)


def _sort_order(
    exp_codes: np.ndarray, step: np.ndarray, n: int
) -> tuple[np.ndarray, Callable[[np.ndarray], np.ndarray]]:
    """The (experience, step) sort order of the rows, and a function taking an array into it."""
    key = exp_codes.astype(np.int64) * (int(step.max()) + 1) + step
    if n == 1 or bool((key[1:] > key[:-1]).all()):  # already sorted (the usual case): no copy
        order = np.arange(n)

        def take(a: np.ndarray) -> np.ndarray:
            return a

    else:
        order = np.argsort(key, kind="stable")

        def take(a: np.ndarray) -> np.ndarray:
            return a[order]

    return order, take


def _experience_starts(codes_s: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(is_start (N,) bool, starts (E,)): where each experience begins among the sorted rows."""
    is_start = np.empty(n, dtype=bool)
    is_start[0] = True
    np.not_equal(codes_s[1:], codes_s[:-1], out=is_start[1:])
    return is_start, np.flatnonzero(is_start)


def _check_steps(
    df: pd.DataFrame,
    order: np.ndarray,
    codes_s: np.ndarray,
    step_s: np.ndarray,
    exp_uniques: np.ndarray,
) -> np.ndarray:
    """Raise unless the k-th sorted row of every experience is its step k; the starts (E,)."""
    n = len(codes_s)
    is_start, starts = _experience_starts(codes_s, n)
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
    return starts


def _check_one_robot(
    df: pd.DataFrame,
    order: np.ndarray,
    codes_s: np.ndarray,
    rob_s: np.ndarray,
    bounds: tuple[np.ndarray, np.ndarray],
    uniques: tuple[np.ndarray, np.ndarray],
) -> None:
    """Raise unless every experience (sorted rows ``starts..ends``) has one robot."""
    starts, ends = bounds
    exp_uniques, robot_uniques = uniques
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


def _validate(
    df: pd.DataFrame,
    repertoire_id: str,
    n_policies: int,
    upload_batch: str | None = None,
) -> _Validated:
    """Check ``df`` (schema, dtypes, ids, steps, robots) and normalise it, sorted by step."""
    n = _check_columns(df)

    # String columns.
    exp_codes, exp_uniques = _string_codes(df, "experience_id", sort=True)
    robot_codes, robot_uniques = _string_codes(df, "robot_id", sort=True)
    rep = _string_codes(df, "repertoire_id", sort=False)
    batch = _string_codes(df, "upload_batch", sort=False)
    upload_batch = _check_repertoire_and_batch(df, repertoire_id, upload_batch, rep, batch)

    # Integer columns, then float columns.
    step, policy = _step_and_policy(df, n_policies)
    floats = {c: _float_column(df, c) for c in FLOAT_COLUMNS}

    # Steps: sort by (experience, step); within each experience the k-th row must be step k.
    order, take = _sort_order(exp_codes, step, n)
    codes_s = take(exp_codes)
    step_s = take(step)
    starts = _check_steps(df, order, codes_s, step_s, exp_uniques)
    ends = np.append(starts[1:], n)

    # One robot per experience.
    rob_s = take(robot_codes)
    _check_one_robot(df, order, codes_s, rob_s, (starts, ends), (exp_uniques, robot_uniques))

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


def _sorted_location(v: _Validated, i: int) -> tuple[str, str]:
    """(``"row r (experience 'e', step k)"``, experience id) of the ``i``-th sorted row."""
    g = int(np.searchsorted(v.starts, i, side="right")) - 1
    eid = str(v.exp_ids[g])
    return f"row {int(v.order[i])} (experience {eid!r}, step {int(v.arrays['step'][i])})", eid


def _first_in_upload_order(v: _Validated, sorted_rows: np.ndarray) -> int:
    """The sorted row among ``sorted_rows`` that comes first in the upload."""
    return int(sorted_rows[np.argmin(v.order[sorted_rows])])


def _check_plausible(v: _Validated, bounds: OutcomeBounds | None, origin: str) -> None:
    """Raise :class:`ArchiveValidationError` at the first physically implausible row.

    Checks, in this order: ``|dx|`` and ``|dy|`` within ``bounds`` (skipped when ``bounds`` is
    None), ``|dyaw| <= pi``, and ``time`` non-decreasing within each experience. (Contiguous
    steps 0..n-1 are checked by :func:`_validate`.) ``origin`` says where ``bounds`` come from.
    """
    if bounds is not None:
        limit = bounds.max_abs_displacement
        for col in ("dx", "dy"):
            beyond = np.flatnonzero(np.abs(v.arrays[col]) > limit)
            if len(beyond):
                i = _first_in_upload_order(v, beyond)
                where, eid = _sorted_location(v, i)
                raise ArchiveValidationError(
                    f"{where}: column {col!r} is {float(v.arrays[col][i])!r} m, beyond the plausibility "
                    f"bound {bounds.describe()} ({origin}). No action of this robot's repertoire "
                    f"moves it that far: check the odometry and the units (metres, not "
                    f"millimetres), or leave the experience out of the upload",
                    row=int(v.order[i]),
                    column=col,
                    experience_id=eid,
                )
    dyaw = v.arrays["dyaw"]
    unwrapped = np.flatnonzero(np.abs(dyaw) > YAW_LIMIT)
    if len(unwrapped):
        i = _first_in_upload_order(v, unwrapped)
        where, eid = _sorted_location(v, i)
        raise ArchiveValidationError(
            f"{where}: column 'dyaw' is {float(dyaw[i])!r} rad, outside the plausibility bound "
            f"-pi <= dyaw <= pi (a yaw change is a wrapped angle, so every rotation has a value "
            f"in [-pi, pi]; the bound holds for any robot). Check the units (radians, not "
            f"degrees) and wrap the angle: (dyaw + pi) % (2 * pi) - pi",
            row=int(v.order[i]),
            column="dyaw",
            experience_id=eid,
        )
    t = v.arrays["time"]
    if v.n_rows > 1:
        continues = np.ones(v.n_rows, dtype=bool)
        continues[v.starts] = False  # the first step of an experience has no predecessor
        backwards = np.flatnonzero((t[1:] < t[:-1]) & continues[1:]) + 1
        if len(backwards):
            i = int(backwards[0])
            where, eid = _sorted_location(v, i)
            raise ArchiveValidationError(
                f"experience {eid!r} goes back in time at {where}: column 'time' is {float(t[i])!r} s "
                f"but step {int(v.arrays['step'][i - 1])} started at {float(t[i - 1])!r} s. 'time' is "
                f"each action's start time on one clock per episode and must be non-decreasing "
                f"within an experience: check the robot's clock (a reset or a time-zone jump) "
                f"and the step numbers",
                row=int(v.order[i]),
                column="time",
                experience_id=eid,
            )


def validate_frame(
    df: pd.DataFrame,
    repertoire_id: str,
    n_policies: int,
    *,
    upload_batch: str | None = None,
    bounds: OutcomeBounds | None = None,
) -> None:
    """Raise :class:`ArchiveValidationError` unless ``df`` is a valid upload.

    Checks columns, dtypes, nulls, finiteness of outcomes/poses/times, the policy-id range
    ``0 <= policy_id < n_policies``, contiguous 0-based steps per experience, one robot per
    experience, the repertoire id, a single upload batch (equal to ``upload_batch`` when
    given), and physical plausibility: ``|dyaw| <= pi``, non-decreasing ``time`` within each
    experience, and, with ``bounds``, ``|dx|, |dy| <= bounds.max_abs_displacement``. Fully
    vectorised. Conflicts with archived experiences are checked by
    :meth:`ExperienceArchive.append`. Rows are named by 0-based position in ``df``.
    """
    v = _validate(df, repertoire_id, n_policies, upload_batch)
    _check_plausible(v, bounds, "given to validate_frame")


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
