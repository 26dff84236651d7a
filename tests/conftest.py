"""Session fixtures: an isolated Prefect (test harness, temporary PREFECT_HOME) and MLflow store."""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

import pytest
import yaml

from clusterte import numerics

# Before numpy loads: the test session runs the pipeline's portable numerics, so its smoke
# summary can be compared bit for bit with the committed one (issue #29).
numerics.apply()

_TMP = Path(tempfile.mkdtemp(prefix="clusterte-tests-"))
os.environ["PREFECT_HOME"] = str(_TMP / "prefect")
os.environ["PREFECT_SERVER_ANALYTICS_ENABLED"] = "false"
os.environ["MLFLOW_TRACKING_URI"] = f"sqlite:///{_TMP / 'mlflow.db'}"
os.environ["CLUSTERTE_ARTIFACT_ROOT"] = str(_TMP / "mlartifacts")

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def prefect_harness():
    from prefect.testing.utilities import prefect_test_harness

    with prefect_test_harness(server_startup_timeout=120):
        yield


@pytest.fixture(scope="session")
def repo() -> Path:
    return REPO


@pytest.fixture(scope="session")
def tmp_root() -> Path:
    return _TMP


class FakeWorld:
    """A world without physics for episode tests: a policy moves the robot straight ahead.

    ``move(params) -> (dx, flipped)`` gives each policy's forward displacement (m, in the
    robot's frame; the fake keeps yaw 0) and whether it flips; ``collision`` flags every action.
    The poses the robot was reset to are recorded in ``resets``.
    """

    settings = SimpleNamespace(policy_duration=1.0, settle_duration=0.0)

    def __init__(self, move, collision: bool = False):
        self.move, self.collision = move, collision
        self.p, self.resets = (0.0, 0.0, 0.0), []

    def reset(self, pose=(0.0, 0.0, 0.0)):
        self.p = tuple(pose)
        self.resets.append(self.p)

    def pose(self):
        return self.p

    def rollout(self, params):
        from clusterte.sim.world import Rollout

        dx, flipped = self.move(params)
        end = (self.p[0] + dx, self.p[1], self.p[2])
        r = Rollout(dx, 0.0, 0.0, self.p, end, flipped, False, False, self.collision)
        self.p = end
        return r


@pytest.fixture()
def fake_world():
    """The :class:`FakeWorld` class (construct it with the moves a test needs)."""
    return FakeWorld


def forward_gait():
    """A tripod gait: hips sweep back while the other tripod lifts, so the robot walks forward.

    Shared by the simulator and reality tests (``from conftest import forward_gait``).
    """
    import numpy as np

    p = np.zeros((6, 2, 3))
    for leg in range(6):
        group = 0.0 if leg in (0, 2, 4) else 0.5
        side = 0.0 if leg < 3 else 0.5
        p[leg, 0] = (1.0, (group + side) % 1.0, 0.5)
        p[leg, 1] = (1.0, (group + 0.75) % 1.0, 0.5)
    return p.ravel()


def smoke_copy(repo: Path, root: Path, name: str) -> str:
    root.mkdir(parents=True, exist_ok=True)
    data = yaml.safe_load((repo / "configs/smoke.yaml").read_text())
    data["output_dir"] = str(root / "outputs")
    path = root / f"{name}.yaml"
    path.write_text(yaml.safe_dump(data))
    if not (root / "conditions").exists():
        (root / "conditions").symlink_to(repo / "configs/conditions")
    return str(path)


@pytest.fixture(scope="session")
def smoke_config(repo, tmp_root) -> str:
    return smoke_copy(repo, tmp_root / "smoke", "smoke")


@pytest.fixture(scope="session")
def first_run(prefect_harness, smoke_config):
    """The smoke pipeline, run once per test session (its results and seconds)."""
    from flows.pipeline import pipeline

    t0 = time.perf_counter()
    results = pipeline(smoke_config)
    return results, time.perf_counter() - t0


@pytest.fixture(scope="session")
def field_config(first_run, smoke_config) -> str:
    """Smoke with its own fleet (so its own archive and model store), up to the re-clustering."""
    from flows.pipeline import pipeline

    data = yaml.safe_load(Path(smoke_config).read_text())
    data["name"] = "smoke_field"
    data["fleet"] = {**data["fleet"], "n_robots": 4, "batch_size": 2}
    config = Path(smoke_config).with_name("smoke_field.yaml")
    config.write_text(yaml.safe_dump(data))
    pipeline(str(config), until="recluster")
    return str(config)
