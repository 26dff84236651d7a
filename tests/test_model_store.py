"""Tests for clusterte.model_store: versions, LATEST, concurrent saves, killed saves."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from clusterte.model_store import (
    DEFAULT_MARKER,
    FAULT_ENV,
    FAULT_POINTS,
    LATEST_NAME,
    LOCK_NAME,
    ModelStore,
)

REPO = Path(__file__).resolve().parents[1]


def writer(tag: str):
    """A model writer like ClusterModel.save + the trace: data first, the marker last."""

    def write(directory: Path) -> None:
        (directory / "model.npz").write_bytes(tag.encode() * 100)
        (directory / "trace.parquet").write_bytes(b"trace")
        (directory / DEFAULT_MARKER).write_text(json.dumps({"tag": tag}))

    return write


def tag_of(directory: Path) -> str:
    return json.loads((directory / DEFAULT_MARKER).read_text())["tag"]


def env(**extra: str) -> dict[str, str]:
    e = {k: v for k, v in os.environ.items() if k != FAULT_ENV}
    e["PYTHONPATH"] = str(REPO) + os.pathsep + e.get("PYTHONPATH", "")
    e.update(extra)
    return e


def only_versions_and_latest(root: Path) -> bool:
    """No debris: only vNNNN directories, LATEST and its lock."""
    names = {p.name for p in root.iterdir()}
    return all(n in (LATEST_NAME, LOCK_NAME) or (n[0] == "v" and n[1:].isdigit()) for n in names)


def test_save_versions_latest(tmp_path):
    store = ModelStore(tmp_path / "models")
    assert store.latest() is None and store.versions() == [] and store.latest_version() is None
    v1, p1 = store.save(writer("a"))
    v2, p2 = store.save(writer("b"))
    assert (v1, v2) == (1, 2) and p1 == tmp_path / "models" / "v0001" and p2.name == "v0002"
    assert store.versions() == [1, 2] and store.latest() == p2 and store.latest_version() == 2
    assert store.version_of(p2) == 2 and store.version_of(store.path(12)) == 12
    with pytest.raises(ValueError, match="not a version directory"):
        store.version_of(tmp_path / "models" / "LATEST")
    assert (tmp_path / "models" / LATEST_NAME).read_text() == "v0002"
    assert tag_of(p1) == "a" and (p1 / "model.npz").read_bytes() == b"a" * 100
    assert only_versions_and_latest(store.root)


def test_a_save_under_a_known_key_returns_that_version(tmp_path):
    """Two fits of the same inputs (a rerun, or two processes at once) agree on one version."""
    store = ModelStore(tmp_path / "models")
    v1, p1 = store.save(writer("a"), key="inputs-1")
    assert store.find("inputs-1") == (1, p1) and store.find("other") is None
    store.save(writer("b"))  # no key: always a new version
    assert store.save(writer("c"), key="inputs-1") == (1, p1)
    assert tag_of(p1) == "a" and store.versions() == [1, 2] and store.latest_version() == 2
    v3, _ = store.save(writer("d"), key="inputs-2")
    assert v3 == 3 and store.find("inputs-2")[0] == 3
    assert only_versions_and_latest(store.root)


def test_writer_without_marker_saves_nothing(tmp_path):
    store = ModelStore(tmp_path / "models")
    store.save(writer("a"))

    def forgets_the_marker(directory: Path) -> None:
        (directory / "model.npz").write_bytes(b"x")

    def fails(directory: Path) -> None:
        raise RuntimeError("out of memory")

    with pytest.raises(ValueError, match="did not write model.json"):
        store.save(forgets_the_marker)
    with pytest.raises(RuntimeError, match="out of memory"):
        store.save(fails)
    assert store.versions() == [1] and store.latest_version() == 1
    assert only_versions_and_latest(store.root)


def test_reads_a_store_written_the_old_way_and_never_reuses_a_number(tmp_path):
    """The layout tasks/recluster.py wrote (mkdir vNNNN, save, LATEST) keeps working."""
    root = tmp_path / "models"
    for n in (1, 2):
        (root / f"v{n:04d}").mkdir(parents=True)
        (root / f"v{n:04d}" / DEFAULT_MARKER).write_text(json.dumps({"tag": f"old{n}"}))
    (root / "v0003").mkdir()  # an old claim whose save was killed: empty, incomplete
    (root / LATEST_NAME).write_text("v0002")
    store = ModelStore(root)
    assert store.latest() == root / "v0002" and store.versions() == [1, 2]
    version, path = store.save(writer("new"))
    assert version == 4 and tag_of(path) == "new"  # v0003 is neither reused nor replaced
    assert not any((root / "v0003").iterdir())
    assert (root / LATEST_NAME).read_text() == "v0004"


def test_latest_names_a_complete_version_only(tmp_path):
    root = tmp_path / "models"
    store = ModelStore(root)
    store.save(writer("a"))
    (root / LATEST_NAME).write_text("v0009")  # points at nothing
    assert store.latest() is None
    version, path = store.save(writer("b"))
    assert version == 2 and store.latest() == path


def test_marker_is_what_cluster_model_writes_last():
    from clusterte.priors import ClusterModel

    assert ClusterModel.JSON_NAME == DEFAULT_MARKER


SAVER = textwrap.dedent(
    """
    import json, sys, time
    from pathlib import Path
    from clusterte.model_store import ModelStore

    root, barrier, me, n = sys.argv[1], Path(sys.argv[2]), sys.argv[3], int(sys.argv[4])
    (barrier / me).touch()
    while len(list(barrier.iterdir())) < n:
        time.sleep(0.002)

    def write(d):
        (d / "model.npz").write_bytes(b"x" * 100_000)
        time.sleep(0.05)  # let the saves overlap
        (d / "model.json").write_text(json.dumps({"tag": me}))

    version, path = ModelStore(root).save(write)
    print(json.dumps({"tag": me, "version": version, "path": str(path)}))
    """
)


@pytest.mark.timeout(120)
def test_concurrent_saves_get_distinct_complete_versions(tmp_path):
    root, barrier = tmp_path / "models", tmp_path / "barrier"
    barrier.mkdir()
    ModelStore(root).save(writer("first"))
    n = 4
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", SAVER, str(root), str(barrier), f"p{i}", str(n)],
            env=env(),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for i in range(n)
    ]
    results = []
    for p in procs:
        out, err = p.communicate(timeout=100)
        assert p.returncode == 0, err
        results.append(json.loads(out))
    versions = sorted(r["version"] for r in results)
    assert versions == [2, 3, 4, 5]  # distinct, none lost, none reused
    store = ModelStore(root)
    assert store.versions() == [1, 2, 3, 4, 5]
    for r in results:  # each process's own model is in the version it was told
        assert tag_of(Path(r["path"])) == r["tag"]
    assert store.latest_version() == 5  # the newest, complete
    assert only_versions_and_latest(root)


@pytest.mark.timeout(120)
@pytest.mark.parametrize("point", FAULT_POINTS)
def test_killed_save_leaves_no_half_version_and_the_next_save_works(tmp_path, point):
    root = tmp_path / "models"
    ModelStore(root).save(writer("before"))
    script = (
        "import sys; from pathlib import Path; from clusterte.model_store import ModelStore\n"
        "def write(d):\n"
        "    (d / 'model.npz').write_bytes(b'half')\n"
        "    (d / 'model.json').write_text('{\"tag\": \"killed\"}')\n"
        "ModelStore(sys.argv[1]).save(write)\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", script, str(root)],
        env=env(**{FAULT_ENV: point}),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == -signal.SIGKILL, proc.stderr

    store = ModelStore(root)
    assert store.latest_version() == 1 and tag_of(store.latest()) == "before"
    # A killed save is either not there at all, or (killed after its claim) complete.
    assert store.versions() == ([1, 2] if point != "after-write" else [1])
    for v in store.versions():
        assert (store.path(v) / DEFAULT_MARKER).is_file()

    version, path = store.save(writer("next"))
    assert version == (3 if point != "after-write" else 2)
    assert store.latest() == path and tag_of(path) == "next"
    assert only_versions_and_latest(root)  # the dead save's temporary files are gone


def test_lock_guards_the_callers_read_decide_write(tmp_path):
    """lock() is reentrant for its own thread: a save inside it does not deadlock."""
    store = ModelStore(tmp_path / "models")
    with store.lock():
        version, _ = store.save(writer("inside"))
        assert store.latest_version() == version == 1
