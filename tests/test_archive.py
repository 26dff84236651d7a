"""Tests for clusterte.archive: validation matrix, plausibility bounds, atomicity, idempotence,
round trips, the fleet upload, scale. (Concurrency and crashes: test_archive_concurrency.py.)"""

from __future__ import annotations

import json
import re
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

_ROOT = Path(__file__).resolve().parents[1]
if str(_ROOT) not in sys.path:  # allow running without an installed package
    sys.path.insert(0, str(_ROOT))

from clusterte.archive import (  # noqa: E402
    COLUMNS,
    DEFAULT_BOUNDS_MULTIPLE,
    FLOAT_COLUMNS,
    SCHEMA,
    ArchiveValidationError,
    ExperienceArchive,
    OutcomeBounds,
    experience_frame,
    upload_fleet_steps,
    validate_file,
    validate_frame,
)
from clusterte.archive import _store as archive_store  # noqa: E402

REP = "rep-abc123"
K = 16


def wrap_yaw(outcomes: np.ndarray) -> np.ndarray:
    """(n, 3) outcomes with dyaw wrapped into [-pi, pi), as every valid upload has it."""
    out = outcomes.copy()
    out[:, 2] = (out[:, 2] + np.pi) % (2 * np.pi) - np.pi
    return out


def make_upload(
    n_exp: int,
    n_steps: int,
    batch: str,
    prefix: str,
    seed: int = 0,
    rep: str = REP,
) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    frames = [
        experience_frame(
            robot_id=f"robot-{i % 3}",
            experience_id=f"{prefix}-{i:03d}",
            policy_ids=rng.integers(0, K, n_steps),
            outcomes=wrap_yaw(rng.normal(size=(n_steps, 3))),
            start_poses=rng.normal(size=(n_steps, 3)),
            times=np.arange(n_steps) * 2.5,
            upload_batch=batch,
            repertoire_id=rep,
        )
        for i in range(n_exp)
    ]
    return pd.concat(frames, ignore_index=True)


@pytest.fixture
def archived(tmp_path: Path) -> tuple[ExperienceArchive, pd.DataFrame]:
    """An archive holding one accepted upload (batch b1, experiences old-000..old-003)."""
    arch = ExperienceArchive(tmp_path / "archive", REP, K)
    old = make_upload(4, 6, "b1", "old", seed=1)
    report = arch.append(old, "b1")
    assert report.n_added == 4
    return arch, old


@pytest.fixture
def upload() -> pd.DataFrame:
    """A valid new upload (batch b2, experiences new-000..new-002, 5 steps each)."""
    return make_upload(3, 5, "b2", "new", seed=2)


# --------------------------------------------------------------------------------------------
# The bad-upload matrix: each case builds a bad upload, names the expected message fragment.
# Frame cases mutate the valid `upload` (and are tried via append() and via ingest_file());
# file cases write raw bytes (ingest_file() only).
# --------------------------------------------------------------------------------------------


def _missing_column(df, old):
    return df.drop(columns=["dx", "dyaw"])


def _wrong_dtype(df, old):
    df = df.copy()
    df["dx"] = df["dx"].astype(str).astype(object)
    df.loc[3, "dx"] = "fast"
    return df


def _int_robot_ids(df, old):
    df = df.copy()
    df["robot_id"] = np.arange(len(df))
    return df


def _float_steps(df, old):
    df = df.copy()
    df["step"] = df["step"].astype(np.float64)
    return df


def _nan_outcome(df, old):
    df = df.copy()
    df.loc[7, "dy"] = np.nan
    return df


def _inf_outcome(df, old):
    df = df.copy()
    df.loc[2, "dyaw"] = np.inf
    return df


def _nan_pose(df, old):
    df = df.copy()
    df.loc[9, "start_yaw"] = np.nan
    return df


def _negative_policy(df, old):
    df = df.copy()
    df.loc[4, "policy_id"] = -1
    return df


def _out_of_range_policy(df, old):
    df = df.copy()
    df.loc[5, "policy_id"] = K
    return df


def _gap_in_steps(df, old):
    gone = (df["experience_id"] == "new-001") & (df["step"] == 2)
    return df[~gone].reset_index(drop=True)


def _duplicate_step(df, old):
    return pd.concat([df, df.iloc[[6]]], ignore_index=True)


def _duplicate_experience_different_content(df, old):
    again = old[old["experience_id"] == "old-002"].copy()
    again["upload_batch"] = "b2"
    again.loc[again["step"] == 3, "dx"] += 0.5
    return pd.concat([df, again], ignore_index=True)


def _wrong_repertoire(df, old):
    df = df.copy()
    df["repertoire_id"] = "rep-other"
    return df


def _mixed_robots(df, old):
    df = df.copy()
    df.loc[1, "robot_id"] = "robot-9"
    return df


def _extra_column(df, old):
    df = df.copy()
    df["battery"] = 1.0
    return df


FRAME_CASES = {
    "missing_column": (_missing_column, r"missing column\(s\): \['dx', 'dyaw'\]"),
    "wrong_dtype": (
        _wrong_dtype,
        r"column 'dx' has dtype .* but must be float64 .*row 3 \(experience 'new-000', step 3\) "
        r"holds 'fast'",
    ),
    "wrong_dtype_string_column": (
        _int_robot_ids,
        r"column 'robot_id' has dtype int64 but must be a string column: row 0 .*astype\(str\)",
    ),
    "wrong_dtype_float_steps": (
        _float_steps,
        r"column 'step' has dtype float64 but must be an integer column \(int32\)",
    ),
    "nan_outcome": (
        _nan_outcome,
        r"column 'dy' is NaN/missing at row 7 \(experience 'new-001', step 2\); outcomes "
        r"\(dx, dy, dyaw\) must be finite",
    ),
    "inf_outcome": (_inf_outcome, r"column 'dyaw' is inf \(infinite\) at row 2 .*must be finite"),
    "nan_pose": (_nan_pose, r"column 'start_yaw' is NaN/missing at row 9 .*start poses"),
    "negative_policy_id": (
        _negative_policy,
        r"column 'policy_id' is negative \(-1\) at row 4 \(experience 'new-000', step 4\)",
    ),
    "out_of_range_policy_id": (
        _out_of_range_policy,
        rf"column 'policy_id' is {K} at row 5 .*out of range: the repertoire has n_policies={K}, "
        rf"so valid ids are 0\.\.{K - 1}",
    ),
    "gap_in_steps": (
        _gap_in_steps,
        r"experience 'new-001' has a gap in its steps: expected step 2 but the next step is 3 at row 7",
    ),
    "duplicate_step": (_duplicate_step, r"experience 'new-001' has step 1 twice \(rows 6 and 15\)"),
    "duplicate_experience_different_content": (
        _duplicate_experience_different_content,
        r"experience 'old-002' \(rows 15\.\.20 of the upload\) is already archived \(upload batch "
        r"'b1', file part-[0-9a-f]+\.parquet\) with different content: first difference at step 3, "
        r"column 'dx'",
    ),
    "wrong_repertoire_id": (
        _wrong_repertoire,
        rf"column 'repertoire_id' is 'rep-other' at row 0 .*must be '{REP}'",
    ),
    "mixed_robots": (_mixed_robots, r"experience 'new-000' mixes robots: row 1"),
    "extra_column": (_extra_column, r"unexpected column\(s\): \['battery'\]"),
}


def _empty_file(path: Path) -> None:
    path.write_bytes(b"")


def _empty_parquet(path: Path) -> None:
    pq.write_table(SCHEMA.empty_table(), path)


def _not_parquet(path: Path) -> None:
    path.write_text("robot_id,experience_id,step\nr0,e0,0\n")


def _corrupt_parquet(path: Path) -> None:
    path.write_bytes(b"PAR1" + bytes(range(200)) + b"PAR1")


FILE_CASES = {
    "empty_file": (_empty_file, r"empty file \(0 bytes\); nothing to ingest"),
    "empty_parquet": (_empty_parquet, r"empty file \(0 rows\); nothing to ingest"),
    "not_a_parquet_file": (_not_parquet, r"not a Parquet file \(no PAR1 magic bytes\)"),
    "corrupt_parquet": (_corrupt_parquet, r"unreadable Parquet file"),
}


@pytest.mark.parametrize("via", ["append", "ingest_file"])
@pytest.mark.parametrize("case", list(FRAME_CASES))
def test_bad_frame_upload_rejected_and_archive_unchanged(archived, upload, tmp_path, case, via):
    arch, old = archived
    mutate, fragment = FRAME_CASES[case]
    bad = mutate(upload, old)
    before = arch.checksum()
    n_before = arch.n_experiences
    with pytest.raises(ArchiveValidationError, match=fragment) as exc:
        if via == "append":
            arch.append(bad, "b2")
        else:
            path = tmp_path / f"{case}.parquet"
            bad.to_parquet(path, index=False)
            arch.ingest_file(path)
    if via == "ingest_file":
        assert str(tmp_path / f"{case}.parquet") in str(exc.value)
    assert arch.checksum() == before
    assert arch.n_experiences == n_before
    assert isinstance(exc.value, ValueError)


@pytest.mark.parametrize("case", list(FILE_CASES))
def test_bad_file_rejected_cleanly_and_archive_unchanged(archived, tmp_path, case):
    arch, _ = archived
    write, fragment = FILE_CASES[case]
    path = tmp_path / f"{case}.parquet"
    write(path)
    before = arch.checksum()
    with pytest.raises(ArchiveValidationError, match=fragment) as exc:
        arch.ingest_file(path)
    # A clear error of our own: no chained pyarrow exception / traceback.
    assert exc.value.__cause__ is None
    assert exc.value.__suppress_context__ or exc.value.__context__ is None
    assert arch.checksum() == before
    with pytest.raises(ArchiveValidationError, match=fragment):
        validate_file(path, REP, K)


def test_error_carries_row_column_and_experience(upload):
    bad = _gap_in_steps(upload, None)
    with pytest.raises(ArchiveValidationError) as exc:
        validate_frame(bad, REP, K)
    assert exc.value.column == "step"
    assert exc.value.experience_id == "new-001"
    assert exc.value.row == 7  # step 3 of new-001 moved up to row 7 after the drop


def test_empty_frame_rejected(archived, upload):
    arch, _ = archived
    before = arch.checksum()
    with pytest.raises(ArchiveValidationError, match=r"upload is empty \(0 rows\)"):
        arch.append(upload.iloc[:0], "b2")
    assert arch.checksum() == before


def test_append_batch_mismatch_rejected(archived, upload):
    arch, _ = archived
    before = arch.checksum()
    with pytest.raises(ArchiveValidationError, match=r"column 'upload_batch' is 'b2' at row 0"):
        arch.append(upload, "b3")
    assert arch.checksum() == before


def test_failure_while_committing_leaves_archive_byte_identical(archived, upload, monkeypatch):
    arch, _ = archived
    before = arch.checksum()

    def boom(root, manifest):
        raise OSError("disk full")

    monkeypatch.setattr(archive_store, "_write_manifest", boom)
    with pytest.raises(OSError, match="disk full"):
        arch.append(upload, "b2")
    assert arch.checksum() == before
    assert sorted(p.name for p in arch.root.iterdir() if p.name.startswith(".")) == []


# --------------------------------------------------------------------------------------------
# Valid uploads
# --------------------------------------------------------------------------------------------


def test_valid_upload_round_trips(tmp_path, upload):
    arch = ExperienceArchive(tmp_path / "a", REP, K)
    assert arch.read().empty and list(arch.read().columns) == list(COLUMNS)
    assert arch.experiences() == []
    shuffled = upload.sample(frac=1.0, random_state=0).reset_index(drop=True)
    report = arch.append(shuffled, "b2")
    assert report.n_added == 3 and report.n_skipped == 0
    assert report.n_rows == report.n_rows_written == len(upload)
    assert report.file is not None and report.file.startswith("part-")
    assert (arch.root / report.file).is_file() and (arch.root / "manifest.json").is_file()

    got = arch.read()
    assert list(got.columns) == list(COLUMNS)
    assert got["step"].dtype == np.int32 and got["policy_id"].dtype == np.int32
    assert all(got[c].dtype == np.float64 for c in FLOAT_COLUMNS)
    expected = upload.sort_values(["experience_id", "step"]).reset_index(drop=True)
    pd.testing.assert_frame_equal(got.astype(object), expected.astype(object))
    assert pq.read_schema(arch.root / report.file).equals(SCHEMA, check_metadata=False)

    sub = arch.read(columns=["policy_id", "dx"])
    assert list(sub.columns) == ["policy_id", "dx"]
    np.testing.assert_array_equal(sub["dx"].to_numpy(), expected["dx"].to_numpy())
    with pytest.raises(ValueError, match="unknown column"):
        arch.read(columns=["speed"])

    st = arch.stats()
    assert st["n_rows"] == 15 and st["n_experiences"] == 3 and st["n_robots"] == 3
    assert st["upload_batches"] == {"b2": {"n_rows": 15, "n_experiences": 3, "n_files": 1}}
    assert st["last_upload"]["upload_batch"] == "b2"
    assert st["last_upload"]["file"] == report.file

    # Reopening sees the same archive; a different repertoire is refused.
    again = ExperienceArchive(tmp_path / "a", REP, K)
    assert again.n_experiences == 3 and again.checksum() == arch.checksum()
    with pytest.raises(ValueError, match="holds experiences for repertoire"):
        ExperienceArchive(tmp_path / "a", "rep-other", K)


def test_ingest_file_round_trip_and_ints_for_floats(archived, upload, tmp_path):
    arch, old = archived
    df = upload.copy()
    df["time"] = np.arange(len(df), dtype=np.int64)  # ints are accepted for float columns
    df["step"] = df["step"].astype(np.int64)
    path = tmp_path / "up.parquet"
    df.to_parquet(path, index=False)
    summary = validate_file(path, REP, K, archive=arch)
    assert (summary.n_rows, summary.n_experiences, summary.upload_batch) == (15, 3, "b2")
    assert (summary.n_new, summary.n_duplicates) == (3, 0)
    report = arch.ingest_file(path)
    assert report.upload_batch == "b2" and report.n_added == 3
    got = arch.read()
    assert len(got) == len(old) + len(upload)
    assert got["time"].dtype == np.float64
    assert got.loc[got["experience_id"] == "new-000", "time"].tolist() == [0.0, 1.0, 2.0, 3.0, 4.0]
    assert arch.stats()["n_files"] == 2


def test_reupload_is_idempotent(archived, upload):
    arch, old = archived
    before = arch.checksum()
    n_rows = len(arch.read())
    report = arch.append(old, "b1")
    assert report.n_added == 0 and report.n_rows_written == 0 and report.file is None
    assert report.skipped == ("old-000", "old-001", "old-002", "old-003")
    assert "skipped" in str(report)
    assert arch.checksum() == before and len(arch.read()) == n_rows

    # The same experience in a later batch is still a duplicate; new ones alongside are added.
    mixed = pd.concat(
        [old[old["experience_id"] == "old-001"].assign(upload_batch="b2"), upload],
        ignore_index=True,
    )
    report = arch.append(mixed, "b2")
    assert report.skipped == ("old-001",)
    assert report.added == ("new-000", "new-001", "new-002")
    assert report.n_rows_written == len(upload)
    assert len(arch.read()) == n_rows + len(upload)
    assert arch.n_experiences == 7
    batches = arch.stats()["upload_batches"]
    assert batches["b2"] == {"n_rows": 15, "n_experiences": 3, "n_files": 1}


def test_experiences_in_step_order(tmp_path):
    arch = ExperienceArchive(tmp_path / "a", REP, K)
    rng = np.random.default_rng(5)
    pids = {f"e{i}": rng.integers(0, K, 4 + i) for i in range(4)}
    outs = {e: wrap_yaw(rng.normal(size=(len(p), 3))) for e, p in pids.items()}
    df = pd.concat(
        [
            experience_frame(
                "r0", e, p, outs[e], np.zeros((len(p), 3)), np.arange(len(p)), "b", REP
            )
            for e, p in pids.items()
        ],
        ignore_index=True,
    )
    # Two uploads, rows scrambled: experiences() still returns every experience in step order.
    scrambled = df.sample(frac=1.0, random_state=3)
    first = scrambled[scrambled["experience_id"].isin(["e1", "e3"])]
    second = scrambled[scrambled["experience_id"].isin(["e0", "e2"])].assign(upload_batch="c")
    arch.append(first, "b")
    arch.append(second, "c")
    exps = arch.experiences()
    assert [e for e, _, _ in exps] == ["e0", "e1", "e2", "e3"]
    for eid, p, o in exps:
        assert p.shape == (len(pids[eid]),) and o.shape == (len(pids[eid]), 3)
        np.testing.assert_array_equal(p, pids[eid])
        np.testing.assert_array_equal(o, outs[eid])


def test_experience_frame_conforms_and_checks_shapes():
    df = experience_frame("r", "e", [1, 2], np.ones((2, 3)), np.zeros((2, 3)), [0.0, 1.0], "b", REP)
    validate_frame(df, REP, K)
    assert list(df.columns) == list(COLUMNS)
    assert df["step"].tolist() == [0, 1] and df["step"].dtype == np.int32
    with pytest.raises(ValueError, match=r"outcomes must have shape \(2, 3\)"):
        experience_frame("r", "e", [1, 2], np.ones((2, 2)), np.zeros((2, 3)), [0, 1], "b", REP)
    with pytest.raises(ValueError, match=r"times must have shape \(2,\)"):
        experience_frame("r", "e", [1, 2], np.ones((2, 3)), np.zeros((2, 3)), [0], "b", REP)


def test_million_row_upload(tmp_path):
    n_steps, n_exp = 20, 50_000
    n = n_steps * n_exp
    rng = np.random.default_rng(0)
    exp_ids = np.array([f"sim-{i:06d}" for i in range(n_exp)], dtype=object)
    robots = np.array([f"robot-{i % 100:03d}" for i in range(n_exp)], dtype=object)
    df = pd.DataFrame(
        {
            "robot_id": np.repeat(robots, n_steps),
            "experience_id": np.repeat(exp_ids, n_steps),
            "step": np.tile(np.arange(n_steps, dtype=np.int32), n_exp),
            "policy_id": rng.integers(0, K, n).astype(np.int32),
            **{c: rng.normal(size=n) for c in FLOAT_COLUMNS},
            "dyaw": rng.uniform(-np.pi, np.pi, n),
            "time": np.tile(np.arange(n_steps) * 2.0, n_exp),
            "upload_batch": "big",
            "repertoire_id": REP,
        }
    )[list(COLUMNS)]
    path = tmp_path / "big.parquet"
    df.to_parquet(path, index=False)
    arch = ExperienceArchive(tmp_path / "a", REP, K)

    t0 = time.perf_counter()
    report = arch.ingest_file(path)
    elapsed = time.perf_counter() - t0
    print(f"\n1e6-row ingest_file (validate + hash + write): {elapsed:.2f} s")
    assert report.n_rows_written == n and report.n_added == n_exp
    assert arch.stats()["n_rows"] == n and arch.n_experiences == n_exp

    t0 = time.perf_counter()
    exps = arch.experiences()
    print(f"1e6-row experiences(): {time.perf_counter() - t0:.2f} s")
    assert len(exps) == n_exp and exps[7][0] == "sim-000007"
    np.testing.assert_array_equal(exps[7][1], df["policy_id"].to_numpy()[140:160])


# --------------------------------------------------------------------------------------------
# Plausibility bounds: one case per bound, each rejected with an unchanged archive checksum
# --------------------------------------------------------------------------------------------

REACH = 0.2  # metres: the largest |dx|, |dy| of the synthetic repertoire below


def synthetic_repertoire(k: int = K) -> pd.DataFrame:
    """(K, 3) intact outcomes whose largest |dx|, |dy| is REACH (policy 3's dy)."""
    rng = np.random.default_rng(11)
    rep = pd.DataFrame(
        {
            "dx": rng.uniform(-0.15, 0.15, k),
            "dy": rng.uniform(-0.1, 0.1, k),
            "dyaw": rng.uniform(-1, 1, k),
        }
    )
    rep.loc[3, "dy"] = -REACH
    rep.loc[5, "dx"] = np.nan  # a non-finite intact outcome is ignored
    return rep


@pytest.fixture
def bounded(tmp_path: Path) -> tuple[ExperienceArchive, OutcomeBounds]:
    """An archive created with bounds (3 x REACH = 0.6 m), holding one upload."""
    bounds = OutcomeBounds.from_repertoire(synthetic_repertoire(), REP)
    arch = ExperienceArchive(tmp_path / "bounded", REP, K, bounds=bounds)
    arch.append(plausible_upload(3, 4, "b1", "old", seed=1), "b1")
    return arch, bounds


def plausible_upload(n_exp: int, n_steps: int, batch: str, prefix: str, seed: int = 0):
    """Like make_upload, with displacements well within the synthetic repertoire's reach."""
    df = make_upload(n_exp, n_steps, batch, prefix, seed)
    df[["dx", "dy"]] *= 0.05
    return df


def test_bounds_come_from_the_repertoire():
    bounds = OutcomeBounds.from_repertoire(synthetic_repertoire(), REP)
    assert bounds.reach == REACH and bounds.multiple == DEFAULT_BOUNDS_MULTIPLE == 3.0
    assert bounds.max_abs_displacement == pytest.approx(0.6)
    assert OutcomeBounds.from_json(bounds.to_json()) == bounds
    assert OutcomeBounds.from_repertoire(synthetic_repertoire(), REP, multiple=5).multiple == 5
    with pytest.raises(ValueError, match=r"no column\(s\) \['dy'\]"):
        OutcomeBounds.from_repertoire(pd.DataFrame({"dx": [0.1]}), REP)
    with pytest.raises(ValueError, match="no finite intact outcome"):
        OutcomeBounds.from_repertoire(pd.DataFrame({"dx": [np.nan], "dy": [np.inf]}), REP)
    with pytest.raises(ValueError, match="multiple must be"):
        OutcomeBounds(REP, 0.2, multiple=0.5)


def _big_dx(df):
    df = df.copy()
    df.loc[6, "dx"] = 1e6  # broken odometry
    return df


def _dy_in_millimetres(df):
    df = df.copy()
    df.loc[df["experience_id"] == "new-001", "dy"] *= 1000.0
    return df


def _dyaw_in_degrees(df):
    df = df.copy()
    df.loc[4, "dyaw"] = 200.0  # degrees, not radians
    return df


def _time_goes_back(df):
    df = df.copy()
    df.loc[8, "time"] = df.loc[7, "time"] - 1.0  # new-001 step 3 before its step 2
    return df


def _steps_start_at_one(df):
    df = df.copy()
    df.loc[df["experience_id"] == "new-002", "step"] += 1
    return df


BOUND_CASES = {
    "abs_dx": (
        _big_dx,
        r"row 6 \(experience 'new-001', step 1\): column 'dx' is 1000000\.0 m, beyond the "
        r"plausibility bound \|dx\|, \|dy\| <= 0\.6 m = 3 x 0\.2 m, the largest \|dx\|, \|dy\| of "
        rf"the intact simulated outcomes of repertoire '{REP}' \(recorded in .*manifest\.json\)\. "
        r".*units \(metres, not millimetres\)",
    ),
    "abs_dy": (
        _dy_in_millimetres,
        r"row \d+ \(experience 'new-001', step \d\): column 'dy' is -?\d+\.\d+ m, beyond the "
        r"plausibility bound \|dx\|, \|dy\| <= 0\.6 m",
    ),
    "dyaw_range": (
        _dyaw_in_degrees,
        r"row 4 \(experience 'new-000', step 4\): column 'dyaw' is 200\.0 rad, outside the "
        r"plausibility bound -pi <= dyaw <= pi .*radians, not degrees",
    ),
    "time_non_decreasing": (
        _time_goes_back,
        r"experience 'new-001' goes back in time at row 8 \(experience 'new-001', step 3\): "
        r"column 'time' is 4\.0 s but step 2 started at 5\.0 s",
    ),
    "steps_contiguous": (
        _steps_start_at_one,
        r"experience 'new-002' has a gap in its steps: expected step 0 but the next step is 1",
    ),
}


@pytest.mark.parametrize("via", ["append", "ingest_file", "cli"])
@pytest.mark.parametrize("case", list(BOUND_CASES))
def test_implausible_upload_rejected_and_archive_unchanged(bounded, tmp_path, case, via, capsys):
    arch, _ = bounded
    mutate, fragment = BOUND_CASES[case]
    bad = mutate(plausible_upload(3, 5, "b2", "new", seed=2))
    before = arch.checksum()
    path = tmp_path / f"{case}.parquet"
    bad.to_parquet(path, index=False)
    if via == "cli":  # `clusterte archive ingest` applies the bounds recorded in the manifest
        from flows.cli import main

        assert main(["archive", "ingest", str(path), "--root", str(arch.root)]) == 2
        err = capsys.readouterr().err
        assert err.startswith("rejected, the archive is unchanged: ")
        assert re.search(fragment, err), err
    else:
        with pytest.raises(ArchiveValidationError, match=fragment) as exc:
            if via == "append":
                arch.append(bad, "b2")
            else:
                arch.ingest_file(path)
        assert exc.value.column in ("dx", "dy", "dyaw", "time", "step")
        assert exc.value.row is not None and exc.value.experience_id is not None
    assert arch.checksum() == before
    assert arch.n_experiences == 3


def test_bounds_are_recorded_and_apply_without_the_repertoire(bounded, tmp_path):
    arch, bounds = bounded
    manifest = json.loads((arch.root / "manifest.json").read_text())
    assert manifest["bounds"]["reach"] == REACH and manifest["bounds"]["multiple"] == 3.0
    assert arch.stats()["bounds"]["max_abs_dx_dy"] == pytest.approx(0.6)
    reopened = ExperienceArchive(arch.root, REP, K)  # no bounds given: the recorded ones apply
    assert reopened.bounds == bounds
    with pytest.raises(ArchiveValidationError, match="beyond the plausibility bound"):
        reopened.append(_big_dx(plausible_upload(3, 5, "b2", "new", seed=2)), "b2")
    # validate_file with the archive applies them too (clusterte archive validate).
    path = tmp_path / "up.parquet"
    _big_dx(plausible_upload(3, 5, "b2", "new", seed=2)).to_parquet(path, index=False)
    with pytest.raises(ArchiveValidationError, match="beyond the plausibility bound"):
        validate_file(path, REP, K, archive=reopened)
    validate_file(path, REP, K)  # without the archive there are no displacement bounds
    # Other bounds than the recorded ones are refused; the same ones are fine.
    ExperienceArchive(arch.root, REP, K, bounds=bounds)
    with pytest.raises(ValueError, match="records the plausibility bounds"):
        ExperienceArchive(arch.root, REP, K, bounds=OutcomeBounds(REP, REACH, multiple=10))
    with pytest.raises(ValueError, match="bounds come from repertoire"):
        ExperienceArchive(tmp_path / "x", REP, K, bounds=OutcomeBounds("rep-other", REACH))


def test_archive_without_recorded_bounds_still_opens_and_records_them(archived):
    """An archive made before bounds existed opens; given bounds are recorded by the next upload."""
    arch, _ = archived
    assert "bounds" not in json.loads((arch.root / "manifest.json").read_text())
    assert ExperienceArchive(arch.root, REP, K).bounds is None
    bounds = OutcomeBounds.from_repertoire(synthetic_repertoire(), REP)
    arch = ExperienceArchive(arch.root, REP, K, bounds=bounds)
    arch.append(plausible_upload(2, 3, "b5", "later", seed=5), "b5")
    assert ExperienceArchive(arch.root, REP, K).bounds == bounds
    assert arch.verify() == []


def test_validate_frame_with_bounds_and_valid_extremes():
    bounds = OutcomeBounds.from_repertoire(synthetic_repertoire(), REP)
    df = plausible_upload(2, 4, "b", "e")
    df.loc[0, "dx"] = bounds.max_abs_displacement  # on the bound: accepted
    df.loc[1, "dyaw"] = -np.pi  # what the simulator's wrap gives: accepted
    df.loc[2, "dyaw"] = np.pi
    df.loc[3, "time"] = df.loc[2, "time"]  # equal times: accepted
    validate_frame(df, REP, K, bounds=bounds)
    df.loc[0, "dx"] = np.nextafter(bounds.max_abs_displacement, 1.0)
    with pytest.raises(ArchiveValidationError, match="column 'dx'"):
        validate_frame(df, REP, K, bounds=bounds)


# --------------------------------------------------------------------------------------------
# The fleet's upload
# --------------------------------------------------------------------------------------------


def fleet_steps(seed: int = 3) -> pd.DataFrame:
    """A step log like run_robot_batch's: 3 robots, shuffled rows, flips and non-finite steps.

    Robots 0 and 1 lose step 1 to a non-finite rollout; robot 1 flips at step 3 (a measured,
    finite displacement); robot 9's only step is non-finite.
    """
    rng = np.random.default_rng(seed)
    rows = []
    for r in range(3):
        n = 5 + r
        for s in range(n):
            nonfinite = r != 2 and s == 1
            flipped = r == 1 and s == 3
            rows.append(
                {
                    "robot_id": f"robot-{r:05d}",
                    "experience_id": f"robot-{r:05d}-epabc",
                    "method": "rte",
                    "step": s,
                    "policy_id": int(rng.integers(0, K)),
                    "dx": np.nan if nonfinite else rng.normal(0, 0.05),
                    "dy": np.nan if nonfinite else rng.normal(0, 0.05),
                    "dyaw": np.nan if nonfinite else rng.uniform(-1, 1),
                    "start_x": rng.normal(),
                    "start_y": rng.normal(),
                    "start_yaw": rng.uniform(-np.pi, np.pi),
                    "flipped": flipped,
                    "valid": not (nonfinite or flipped),
                    "time": 2.0 * (s + 1),
                }
            )
    rows.append({**rows[1], "robot_id": "robot-00009", "experience_id": "robot-00009-epabc"})
    return pd.DataFrame(rows).sample(frac=1.0, random_state=0).reset_index(drop=True)


def test_upload_fleet_steps_keeps_flips_and_drops_only_nonfinite_steps(tmp_path):
    steps = fleet_steps()
    ours = ExperienceArchive(tmp_path / "ours", REP, K)
    report = upload_fleet_steps(ours, steps, "fleet-batch0000", 2.0)
    assert (report.n_added, report.n_skipped) == (3, 0)  # robot 9 had no finite step
    got = ours.read().sort_values(["experience_id", "step"])
    assert got.groupby("experience_id")["step"].apply(list).tolist() == [
        [0, 1, 2, 3],
        [0, 1, 2, 3, 4],
        [0, 1, 2, 3, 4, 5, 6],
    ]
    # Robot 1's flip (its original step 3, now step 2) is uploaded with its measured outcome.
    flip = steps[(steps["robot_id"] == "robot-00001") & steps["flipped"]].iloc[0]
    row = got[(got["experience_id"] == "robot-00001-epabc") & (got["step"] == 2)].iloc[0]
    assert (row["policy_id"], row["dx"], row["dy"]) == (flip["policy_id"], flip["dx"], flip["dy"])
    first = got[got["experience_id"] == "robot-00000-epabc"].iloc[0]
    assert first["time"] == 0.0  # start times: end time minus the action's duration
    again = upload_fleet_steps(ours, steps, "fleet-batch0001", 2.0)
    assert again.n_added == 0 and again.n_skipped == 3
    nan = steps.assign(dx=np.nan)
    nothing = upload_fleet_steps(ours, nan, "fleet-batch0002", 2.0)
    assert (nothing.n_rows, nothing.file, nothing.added) == (0, None, ())


def test_records_follow_ingest_order_and_experiences_can_be_selected(archived, upload):
    arch, _ = archived
    arch.append(upload, "b2")
    rec = arch.records()
    assert list(rec["upload_batch"]) == ["b1"] * 4 + ["b2"] * 3
    assert list(rec["experience_id"][:4]) == [f"old-{i:03d}" for i in range(4)]
    # robot-0 ran old-000, old-003, then new-000: its ordinals in ingest order.
    robot0 = rec[rec["robot_id"] == "robot-0"]
    assert list(robot0["experience_id"]) == ["old-000", "old-003", "new-000"]
    assert list(robot0["ordinal"]) == [0, 1, 2]
    assert rec["hash"].str.len().min() > 0 and (rec["n_steps"] > 0).all()
    chosen = arch.experiences(["new-001", "old-002"])
    assert [e[0] for e in chosen] == ["new-001", "old-002"]
    full = dict((e[0], e) for e in arch.experiences())
    np.testing.assert_array_equal(chosen[0][2], full["new-001"][2])
    with pytest.raises(KeyError, match="not in the archive"):
        arch.experiences(["old-000", "nowhere"])
    empty = ExperienceArchive(arch.root.parent / "empty", REP, K).records()
    assert len(empty) == 0 and "ordinal" in empty.columns
