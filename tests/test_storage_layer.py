"""The durable-storage layer (clusterte._io), the simulator's joint-damping bound and its config
check, and the library's one wrap_angle (issue #31)."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import pytest
import yaml

import clusterte.archive._store as archive_store
import clusterte.model_store as model_store
from clusterte import _angles
from clusterte._io import (
    FaultPoints,
    append_durably,
    atomic_write,
    atomic_write_bytes,
    jsonable,
    replace_durably,
    sync_tree,
)
from clusterte.config import load_config
from clusterte.sim import world
from clusterte.sim.conditions import ConfigFileError
from clusterte.sim.world import (
    JOINT_DAMPING_LIMIT,
    SimSettings,
    joint_damping_is_stable,
    stable_joint_damping,
)
from flows.cli import main

REPO = Path(__file__).resolve().parents[1]


def names(directory: Path) -> set[str]:
    return {p.name for p in directory.iterdir()}


# --- atomic writes --------------------------------------------------------------------------


class Boom(Exception):
    pass


def boom() -> None:
    raise Boom


def test_atomic_write_replaces_the_file_and_leaves_no_temporary_file(tmp_path):
    path = tmp_path / "f.json"
    assert atomic_write_bytes(path, b"old") == path
    atomic_write_bytes(path, b"new content")
    assert path.read_bytes() == b"new content" and names(tmp_path) == {"f.json"}
    assert path.stat().st_mode & 0o777 == 0o600  # tempfile.mkstemp's, as before
    shared = tmp_path / "shared.json"
    atomic_write_bytes(shared, b"{}", mode=0o666, strict=True)  # open(path, "w")'s
    umask = os.umask(0)
    os.umask(umask)
    assert shared.stat().st_mode & 0o777 == 0o666 & ~umask


def test_the_fault_hook_firing_leaves_the_old_content_and_no_temporary_file(tmp_path):
    path = tmp_path / "manifest.json"
    path.write_bytes(b"old")
    seen = []

    def hook() -> None:  # the first half is in the temporary file when the hook fires
        (tmp,) = (p for p in tmp_path.iterdir() if p.name.startswith(".m-"))
        seen.append(tmp.read_bytes())
        raise Boom

    with pytest.raises(Boom):
        atomic_write_bytes(path, b"0123456789", prefix=".m-", fault=hook)
    assert seen == [b"01234"]
    assert path.read_bytes() == b"old" and names(tmp_path) == {"manifest.json"}
    with pytest.raises(Boom):
        atomic_write(path, lambda fh: (fh.write(b"torn"), boom()))
    assert path.read_bytes() == b"old" and names(tmp_path) == {"manifest.json"}


def test_a_killed_writer_leaves_the_old_file_and_a_torn_temporary_file(tmp_path):
    path = tmp_path / "LATEST"
    path.write_bytes(b"v0001")
    script = (
        "import sys; from clusterte._io import FaultPoints, atomic_write_bytes\n"
        "faults = FaultPoints('STORAGE_TEST_FAULT', ('mid',))\n"
        "atomic_write_bytes(sys.argv[1], b'v0002', prefix='.L-', fault=faults.hook('mid'))\n"
    )
    env = {**os.environ, "STORAGE_TEST_FAULT": "mid"}
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    proc = subprocess.run(
        [sys.executable, "-c", script, str(path)], env=env, capture_output=True, timeout=60
    )
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    assert path.read_bytes() == b"v0001"
    (torn,) = (p for p in tmp_path.iterdir() if p.name != "LATEST")
    assert torn.name.startswith(".L-") and torn.name.endswith(".tmp")
    assert torn.read_bytes() == b"v0"


def test_fault_points_fire_only_when_named_and_know_their_names(monkeypatch):
    faults = FaultPoints("STORAGE_TEST_FAULT", ("a", "b"))
    monkeypatch.delenv("STORAGE_TEST_FAULT", raising=False)
    faults("a")
    faults.hook("b")()
    monkeypatch.setenv("STORAGE_TEST_FAULT", "b")
    faults("a")  # another point: no kill
    with pytest.raises(ValueError, match="unknown fault point 'c'"):
        faults("c")
    with pytest.raises(ValueError, match="unknown fault point"):
        faults.hook("c")
    # The stores' crash tests drive these by their environment variables.
    assert archive_store._fault_point.env == "CLUSTERTE_ARCHIVE_FAULT"
    assert archive_store._fault_point.points == archive_store.FAULT_POINTS
    assert model_store._fault_point.env == "CLUSTERTE_MODEL_STORE_FAULT"
    assert model_store._fault_point.points == model_store.FAULT_POINTS


def test_append_replace_and_tree_sync(tmp_path):
    journal = tmp_path / "journal.jsonl"
    assert append_durably(journal, b'{"op": "act"}\n') == 14
    assert append_durably(journal, b"x\n") == 16
    assert journal.read_bytes() == b'{"op": "act"}\nx\n'
    staged = tmp_path / ".part-1.tmp"
    staged.write_bytes(b"part")
    final = replace_durably(staged, tmp_path / "part-1.parquet")
    assert final.read_bytes() == b"part" and not staged.exists()
    (tmp_path / "d" / "e").mkdir(parents=True)
    (tmp_path / "d" / "e" / "f").write_bytes(b"f")
    sync_tree(tmp_path / "d")  # every file and directory; nothing changes
    assert (tmp_path / "d" / "e" / "f").read_bytes() == b"f"


# --- the JSON converter ---------------------------------------------------------------------


def test_jsonable_turns_non_finite_floats_into_null_unless_kept():
    obj = {
        1: [math.nan, np.float64(np.inf), np.float32(-np.inf), 0.5],
        "a": np.array([[1.0, np.nan], [np.inf, 2.0]]),
        "n": (np.int64(3), np.bool_(True), None, "s"),
        "p": Path("out") / "x.json",
    }
    strict = jsonable(obj)
    assert strict == {
        "1": [None, None, None, 0.5],
        "a": [[1.0, None], [None, 2.0]],
        "n": [3, True, None, "s"],
        "p": str(Path("out") / "x.json"),
    }
    assert type(strict["n"][0]) is int and type(strict["n"][1]) is bool
    json.dumps(strict, allow_nan=False)  # strict JSON
    kept = jsonable(obj, keep_non_finite=True)
    assert math.isnan(kept["1"][0]) and kept["1"][1:3] == [math.inf, -math.inf]
    assert json.dumps(kept["a"], allow_nan=True) == "[[1.0, NaN], [Infinity, 2.0]]"
    assert jsonable(np.float64(2.5)) == 2.5 and jsonable(np.array(3.0)) == 3.0


# --- wrap_angle -----------------------------------------------------------------------------


def test_the_simulator_uses_the_librarys_one_wrap_angle_bit_for_bit():
    assert world.wrap_angle is _angles.wrap_angle
    rng = np.random.default_rng(0)
    edges = [np.pi, -np.pi, 2 * np.pi, -3 * np.pi, np.nextafter(np.pi, 4), 0.0, -0.0, 1e-300]
    a = np.concatenate([edges, rng.uniform(-20, 20, 5000), np.pi * rng.integers(-9, 9, 500)])
    before = (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi  # what world.py defined
    after = _angles.wrap_angle(a)
    assert after.dtype == before.dtype and np.array_equal(
        after.view(np.int64), before.view(np.int64)
    )
    assert np.all((after >= -np.pi) & (after < np.pi))
    for x in a[:200].tolist():  # the rollout wraps Python floats
        assert (
            float(_angles.wrap_angle(x))
            == _angles.wrap_angle_scalar(x)
            == float((np.asarray(x) + np.pi) % (2 * np.pi) - np.pi)
        )


# --- the joint-damping bound ----------------------------------------------------------------


@pytest.mark.parametrize("timestep, mass", [(1 / 120, 1.1947), (0.01, 1.0), (1 / 480, 0.83)])
def test_stable_joint_damping_is_the_largest_value_the_simulator_accepts(timestep, mass):
    exact = stable_joint_damping(1.0, timestep, mass)
    assert joint_damping_is_stable(exact, timestep, mass)
    assert not joint_damping_is_stable(math.nextafter(exact, 1.0), timestep, mass)
    assert exact == pytest.approx(JOINT_DAMPING_LIMIT * mass / timestep, rel=1e-12)
    drawn = stable_joint_damping(1.0, timestep, mass, decimals=6)  # a robustness draw's rule
    assert drawn == round(drawn, 6) and 0 <= exact - drawn < 1e-6
    SimSettings(timestep=timestep, mass_scale=mass, joint_damping=drawn)
    SimSettings(timestep=timestep, mass_scale=mass, joint_damping=exact)
    assert stable_joint_damping(0.001, timestep, mass) == 0.001  # below: unchanged
    assert stable_joint_damping(0.001, timestep, mass, decimals=6) == 0.001


def _smoke_config(tmp_path: Path, systematic: dict) -> Path:
    data = yaml.safe_load((REPO / "configs/smoke.yaml").read_text())  # timestep 0.01
    (tmp_path / "conditions").symlink_to(REPO / "configs/conditions")
    data["reality"] = {"systematic": systematic, "jitter": {"joint_damping": 0.003}}
    path = tmp_path / "gap.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def test_a_systematic_damping_at_or_below_the_bound_validates(tmp_path):
    path = _smoke_config(tmp_path, {"joint_damping": 0.05, "mass_scale": 2.5})  # bound 0.0625
    assert load_config(path).reality.systematic["joint_damping"] == 0.05


def test_a_systematic_damping_above_the_bound_is_refused(tmp_path, capsys, monkeypatch):
    path = _smoke_config(tmp_path, {"joint_damping": 0.05})  # bound 0.025 at 1/100 s, mass 1
    with pytest.raises(ConfigFileError) as err:
        load_config(path)
    message = str(err.value)
    assert str(path) in message and "reality.systematic.joint_damping" in message
    assert "stability bound 0.025" in message
    assert main(["validate-config", str(path)]) == 2
    stderr = capsys.readouterr().err
    assert str(path) in stderr and "reality.systematic.joint_damping 0.05" in stderr
    # `clusterte run` refuses it before any stage runs.
    never = types.ModuleType("flows.pipeline")
    never.pipeline = lambda *a, **k: pytest.fail("the pipeline ran")  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "flows.pipeline", never)
    assert main(["run", str(path)]) == 2
    assert "stability bound 0.025" in capsys.readouterr().err
