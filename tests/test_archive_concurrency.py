"""The archive under concurrent writers and crashes: no lost upload, never a half-written state.

Writers are separate processes running `clusterte archive ingest` (``flows.cli.main``); crashes
are real SIGKILLs at named points of the ingest (``CLUSTERTE_ARCHIVE_FAULT``, test only).
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import filelock
import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

from clusterte.archive import (
    FAULT_ENV,
    FAULT_POINTS,
    LOCK_NAME,
    MANIFEST_NAME,
    ExperienceArchive,
    OutcomeBounds,
    experience_frame,
)
from clusterte.archive._store import _StagedPart

REPO = Path(__file__).resolve().parents[1]
REP = "rep-concurrency"
K = 12
BOUNDS = OutcomeBounds(REP, reach=0.3)


def one_experience(eid: str, batch: str, seed: int, n_steps: int = 4) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    outcomes = np.column_stack(
        [
            rng.uniform(-0.3, 0.3, n_steps),
            rng.uniform(-0.3, 0.3, n_steps),
            rng.uniform(-3, 3, n_steps),
        ]
    )
    return experience_frame(
        f"robot-{seed % 5}",
        eid,
        rng.integers(0, K, n_steps),
        outcomes,
        rng.normal(size=(n_steps, 3)),
        np.arange(n_steps) * 3.0,
        batch,
        REP,
    )


def write_upload(path: Path, eid: str, batch: str, seed: int, n_steps: int = 4) -> Path:
    one_experience(eid, batch, seed, n_steps).to_parquet(path, index=False)
    return path


def new_archive(root: Path) -> ExperienceArchive:
    """An archive with bounds and one experience, so the CLI finds it by its manifest alone."""
    arch = ExperienceArchive(root, REP, K, bounds=BOUNDS)
    arch.append(one_experience("seed-exp", "seed-batch", 0), "seed-batch")
    return arch


def env(**extra: str) -> dict[str, str]:
    e = {k: v for k, v in os.environ.items() if k != FAULT_ENV}
    e["PYTHONPATH"] = str(REPO) + os.pathsep + e.get("PYTHONPATH", "")
    e.update(extra)
    return e


def counted_from_disk(root: Path) -> tuple[dict[str, int], set[str]]:
    """({experience_id: rows} over the parts the manifest lists, part files present on disk).

    Read from the Parquet files themselves, not from the manifest's counts; an experience id in
    two listed parts would show up as a failed assertion here.
    """
    manifest = json.loads((root / MANIFEST_NAME).read_text())
    rows: dict[str, int] = {}
    for part in manifest["parts"]:
        ids = pq.read_table(root / part["file"], columns=["experience_id"]).column(0).to_pylist()
        assert len(ids) == part["n_rows"]
        for eid in set(ids):
            assert eid not in rows, f"{eid} archived twice"
            rows[eid] = ids.count(eid)
    on_disk = {p.name for p in root.glob("part-*.parquet")}
    return rows, on_disk


def assert_consistent(root: Path) -> dict[str, int]:
    """The manifest agrees with the parts counted from disk; returns {experience_id: rows}."""
    manifest = json.loads((root / MANIFEST_NAME).read_text())
    rows, on_disk = counted_from_disk(root)
    assert set(rows) == set(manifest["experiences"])
    assert {e: m["n_steps"] for e, m in manifest["experiences"].items()} == rows
    assert {p["file"] for p in manifest["parts"]} <= on_disk
    assert ExperienceArchive(root, REP, K).verify() == []
    return rows


# --------------------------------------------------------------------------------------------
# Many writers at once
# --------------------------------------------------------------------------------------------

# A worker: waits at a file barrier before each round, then runs `clusterte archive ingest`
# on its files for that round (its own experience and the round's shared one).
WORKER = textwrap.dedent(
    """
    import sys, time
    from pathlib import Path
    from flows.cli import main

    root, barrier, worker, n_workers, rounds = sys.argv[1], Path(sys.argv[2]), *map(int, sys.argv[3:6])
    uploads = Path(sys.argv[6])
    for r in range(rounds):
        (barrier / f"ready-{r}-{worker}").touch()
        waited = 0
        while len(list(barrier.glob(f"ready-{r}-*"))) < n_workers:
            time.sleep(0.002)
            waited += 1
            if waited > 30000:  # a worker died: do not wait for it forever
                sys.exit(3)
        own = uploads / f"w{worker}-r{r}.parquet"
        shared = uploads / f"shared-r{r}.parquet"
        files = [own, shared] if worker % 2 else [shared, own]
        for f in files:
            rc = main(["archive", "ingest", str(f), "--root", root])
            if rc != 0:
                sys.exit(10 + rc)
    """
)


@pytest.mark.timeout(120)
@pytest.mark.extended
def test_stress_concurrent_ingests_lose_nothing(tmp_path):
    n_workers, rounds = 8, 4
    root = tmp_path / "archive"
    new_archive(root)
    uploads, barrier = tmp_path / "uploads", tmp_path / "barrier"
    uploads.mkdir()
    barrier.mkdir()
    expected = {"seed-exp"}
    for r in range(rounds):
        write_upload(uploads / f"shared-r{r}.parquet", f"shared-{r}", f"shared-batch-{r}", 1000 + r)
        expected.add(f"shared-{r}")
        for w in range(n_workers):
            eid = f"w{w}-r{r}"
            write_upload(uploads / f"{eid}.parquet", eid, f"batch-{eid}", 10 * w + r, 2 + w % 3)
            expected.add(eid)

    procs = [
        subprocess.Popen(
            [sys.executable, "-c", WORKER, str(root), str(barrier), str(w), str(n_workers)]
            + [str(rounds), str(uploads)],
            cwd=tmp_path,
            env=env(),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for w in range(n_workers)
    ]
    # Meanwhile, a reader: every state it sees is complete (each listed part is there and
    # holds exactly the experiences and rows the manifest says).
    reads = 0
    while any(p.poll() is None for p in procs):
        reader = ExperienceArchive(root, REP, K)
        stats = reader.stats()
        df = reader.read(columns=["experience_id"])
        # a writer may commit between the two reads: compare only when both saw one state
        if reader.stats() == stats:
            assert len(df) == stats["n_rows"]
            assert df["experience_id"].nunique() == stats["n_experiences"]
            reads += 1
        time.sleep(0.01)  # leave the CPU to the writers
    outputs = [p.communicate() for p in procs]
    for p, (_, err) in zip(procs, outputs, strict=True):
        assert p.returncode == 0, err
    assert reads >= 1

    rows = assert_consistent(root)
    assert set(rows) == expected  # every experience of every upload, exactly once
    # Each shared upload was added by exactly one writer and skipped by all the others.
    added = [int(n) for out, _ in outputs for n in re.findall(r"(\d+) experiences added", out)]
    assert sum(added) == len(expected) - 1 and len(added) == 2 * n_workers * rounds
    skipped = sum(int(n) for out, _ in outputs for n in re.findall(r"(\d+) already archived", out))
    assert skipped == (n_workers - 1) * rounds
    # No debris: a clean run leaves only the manifest, its lock and the listed parts.
    manifest = json.loads((root / MANIFEST_NAME).read_text())
    assert {p.name for p in root.iterdir()} == {MANIFEST_NAME, LOCK_NAME} | {
        p["file"] for p in manifest["parts"]
    }


@pytest.mark.timeout(120)
def test_cli_processes_started_at_once_both_land(tmp_path):
    """The issue's reproduction: `clusterte archive ingest` processes started together."""
    root = tmp_path / "archive"
    new_archive(root)
    files = [write_upload(tmp_path / f"u{i}.parquet", f"u{i}", f"b{i}", 50 + i) for i in range(4)]
    procs = [
        subprocess.Popen(
            [sys.executable, "-m", "flows.cli", "archive", "ingest", str(f), "--root", str(root)],
            cwd=REPO,
            env=env(),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for f in files
    ]
    for p in procs:
        _, err = p.communicate()
        assert p.returncode == 0, err
    assert set(assert_consistent(root)) == {"seed-exp"} | {f"u{i}" for i in range(4)}


# --------------------------------------------------------------------------------------------
# Crashes
# --------------------------------------------------------------------------------------------


def archive_files(root: Path) -> set[str]:
    return {p.name for p in root.iterdir()}


@pytest.mark.timeout(120)
@pytest.mark.parametrize("point", FAULT_POINTS)
def test_ingest_killed_leaves_the_archive_valid_and_the_next_ingest_succeeds(tmp_path, point):
    root = tmp_path / "archive"
    arch = new_archive(root)
    manifest_before = (root / MANIFEST_NAME).read_bytes()
    rows_before = arch.read()
    upload = write_upload(tmp_path / "killed.parquet", "killed-exp", "killed-batch", 7)

    proc = subprocess.run(
        [sys.executable, "-m", "flows.cli", "archive", "ingest", str(upload), "--root", str(root)],
        cwd=REPO,
        env=env(**{FAULT_ENV: point}),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == -signal.SIGKILL, proc.stderr

    committed = point == "after-manifest-write"
    after = ExperienceArchive(root, REP, K)
    assert after.verify() == []
    if committed:  # fully updated
        assert set(after.experience_ids()) == {"seed-exp", "killed-exp"}
    else:  # unchanged: the same manifest, the same rows; the debris is not part of it
        assert (root / MANIFEST_NAME).read_bytes() == manifest_before
        pd.testing.assert_frame_equal(after.read(), rows_before)
        debris = archive_files(root) - {MANIFEST_NAME, LOCK_NAME, *rows_before_parts(root)}
        expect = {
            "after-part-stage": r"\.part-.*\.tmp",
            "after-part-write": r"part-[0-9a-f]{32}\.parquet",
            "during-manifest-write": r"part-[0-9a-f]{32}\.parquet|\.manifest-.*\.tmp",
        }[point]
        assert debris and all(re.fullmatch(expect, d) for d in debris), debris

    # The next ingest is not blocked by the dead writer's lock, sweeps its debris, succeeds.
    nxt = ExperienceArchive(root, REP, K)
    nxt.ingest_file(write_upload(tmp_path / "next.parquet", "next-exp", "next-batch", 8))
    retry = nxt.ingest_file(upload)  # the robot retries the killed upload: idempotent
    assert retry.added == (() if committed else ("killed-exp",))
    assert set(assert_consistent(root)) == {"seed-exp", "killed-exp", "next-exp"}
    manifest = json.loads((root / MANIFEST_NAME).read_text())
    assert archive_files(root) == {MANIFEST_NAME, LOCK_NAME} | {
        p["file"] for p in manifest["parts"]
    }


def rows_before_parts(root: Path) -> set[str]:
    return {p["file"] for p in json.loads((root / MANIFEST_NAME).read_text())["parts"]}


def test_sweep_keeps_a_live_writers_staging_file(tmp_path):
    """Another process's sweep removes a dead writer's staging file, never a live one's."""
    root = tmp_path / "archive"
    new_archive(root)
    live = _StagedPart(root)  # held (flock) by this process, as during a real ingest
    dead = root / ".part-deadbeef.tmp"
    dead.write_bytes(b"left by a killed writer")
    try:
        upload = write_upload(tmp_path / "u.parquet", "u", "b", 3)
        proc = subprocess.run(
            [sys.executable, "-m", "flows.cli", "archive", "ingest", str(upload)]
            + ["--root", str(root)],
            cwd=REPO,
            env=env(),
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert proc.returncode == 0, proc.stderr
        assert live.path.exists() and not dead.exists()
    finally:
        live.close()
    assert not live.path.exists()


def test_lock_of_a_killed_holder_is_released(tmp_path):
    """A writer killed while holding the manifest lock does not block the next one."""
    root = tmp_path / "archive"
    new_archive(root)
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys, time, filelock; held = filelock.FileLock(sys.argv[1]); held.acquire(); "
            "print('locked', flush=True); time.sleep(600)",
            str(root / LOCK_NAME),
        ],
        env=env(),
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "locked"
        lock = filelock.FileLock(str(root / LOCK_NAME), timeout=0)
        with pytest.raises(filelock.Timeout):
            lock.acquire()
        holder.send_signal(signal.SIGKILL)
        holder.wait(timeout=30)
        lock.acquire(timeout=30)  # the OS released the dead holder's lock
        lock.release()
    finally:
        holder.kill()
        holder.wait()
    ExperienceArchive(root, REP, K).append(one_experience("after", "after-b", 4), "after-b")
    assert set(assert_consistent(root)) == {"seed-exp", "after"}
