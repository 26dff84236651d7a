"""The field loop (issue #24) on the smoke pipeline's outputs: the service in a real process,
robots over HTTP, the archive, the re-clustering and the model pinning."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

pytestmark = pytest.mark.slow

SERVE = "import sys; from flows.cli import main; sys.exit(main())"


@pytest.fixture(scope="module")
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


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """``clusterte serve`` in a subprocess."""

    def __init__(self, config: str, state_dir: Path, repo: Path) -> None:
        self.config, self.state_dir, self.repo = config, state_dir, repo
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.log = state_dir.parent / f"serve-{self.port}.log"
        self.proc: subprocess.Popen | None = None

    def start(self) -> Server:
        from clusterte.field import FieldClient

        self.state_dir.parent.mkdir(parents=True, exist_ok=True)
        cmd = [sys.executable, "-c", SERVE, "serve", self.config, "--port", str(self.port)]
        cmd += ["--state-dir", str(self.state_dir)]
        env = {k: v for k, v in os.environ.items() if k != "CLUSTERTE_TOKEN"}
        with open(self.log, "a") as log:
            self.proc = subprocess.Popen(
                cmd, cwd=self.repo, env=env, stdout=log, stderr=subprocess.STDOUT
            )
        with FieldClient(self.url, retry_window=0, timeout=5) as client:
            for _ in range(240):
                if self.proc.poll() is not None:
                    raise RuntimeError(f"serve exited: {self.log.read_text()[-2000:]}")
                try:
                    client.health()
                    return self
                except Exception:
                    time.sleep(0.25)
        raise RuntimeError(f"serve did not answer: {self.log.read_text()[-2000:]}")

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            self.proc.wait(timeout=30)


@pytest.fixture()
def server(field_config, repo, tmp_path):
    s = Server(field_config, tmp_path / "field-state", repo).start()
    yield s
    s.kill()


def in_process(job, model_dir: Path) -> pd.DataFrame:
    from clusterte.fleet import run_robot

    return run_robot(replace(job, model_dir=str(model_dir)))


def same_episode(remote: pd.DataFrame, local: pd.DataFrame) -> None:
    drop = ["plan_seconds", "experience_id"]
    pd.testing.assert_frame_equal(
        remote.drop(columns=drop).reset_index(drop=True),
        local.drop(columns=drop).reset_index(drop=True),
        check_exact=True,
    )


def test_field_robots_over_http_equal_in_process_episodes_and_the_loop_closes(server, field_config):
    from clusterte.archive import ExperienceArchive
    from clusterte.field import FieldClient
    from clusterte.field.robots import run_field_robot
    from clusterte.model_store import ModelStore
    from flows.field import field_jobs, field_settings
    from flows.recluster import recluster

    settings = field_settings(field_config)
    store = ModelStore(settings.models_root)
    v1 = store.latest_version()
    jobs, rep = field_jobs(field_config, 2, "proposed")
    archive = ExperienceArchive(settings.archive_root, rep, _n_policies(settings))
    n_before = archive.n_experiences
    with FieldClient(server.url) as client:
        remote = [run_field_robot(job, client, rep) for job in jobs]
        for (steps, record), job in zip(remote, jobs, strict=True):
            assert record["model_version"] == v1 and record["closed"]["archived"]
            same_episode(steps, in_process(job, store.path(v1)))
        assert archive.n_experiences == n_before + 2
        ids = set(archive.experience_ids())
        assert {r["session_id"] for _, r in remote} <= ids
        # A close retried after its answer was lost answers the same report, archives nothing.
        again = client.request("POST", f"/sessions/{remote[0][1]['session_id']}/close")
        assert again == remote[0][1]["closed"] and archive.n_experiences == n_before + 2

        pinned = client.open("robot-pinned", "proposed", rep)
        assert pinned.record["model_version"] == v1
        scheduled = recluster(field_config)  # sees the field experiences, moves `current`
        assert not scheduled.skipped and scheduled.n_experiences == n_before + 2
        v2 = store.latest_version()
        assert v2 > v1 and client.models()["current"] == v2
        fresh = client.open("robot-fresh", "proposed", rep)
        assert fresh.record["model_version"] == v2
        d = pinned.act([0.0, 0.0, 0.0], [0.5, 0.0])
        assert client.request("GET", f"/sessions/{pinned.session_id}")["model_version"] == v1
        assert d.policy_id >= 0


def _n_policies(settings) -> int:
    from clusterte.adapt.context import AdaptationContext

    return AdaptationContext.load(settings.context_path).K


def test_a_killed_service_continues_open_sessions_from_their_journal(server, field_config):
    """SIGKILL mid-episode, restart: the open session replays its journal and the episode
    equals the in-process one; a close acknowledged before the kill stays archived."""
    from clusterte.adapt.episode import drive_episode
    from clusterte.field import FieldClient
    from clusterte.fleet import deployed_robot, tag_steps
    from clusterte.model_store import ModelStore
    from flows.field import field_jobs, field_settings

    settings = field_settings(field_config)
    job = field_jobs(field_config, 1, "proposed", first=200_000)[0][0]
    rep = settings.repertoire_id
    killed = []

    def kill_and_restart(row: dict) -> None:
        if row["step"] == 2 and not killed:
            server.kill()
            server.start()
            killed.append(row["step"])

    with FieldClient(server.url, retry_window=90) as client:
        session = client.open(job.robot_id, job.method, rep, seed=job.seed)
        with deployed_robot(job) as (world, task, measure):
            steps = drive_episode(world, session, task, on_step=kill_and_restart, measure=measure)
        assert killed == [2]
        report = session.close()
    version = session.record["model_version"]
    local = in_process(job, ModelStore(settings.models_root).path(version))
    same_episode(tag_steps(steps, job), local)
    assert report["archived"] and report["n_steps"] == len(local)


def test_sixteen_concurrent_sessions_all_reach_the_archive(server, field_config):
    from clusterte.archive import ExperienceArchive
    from clusterte.field import FieldClient
    from flows.field import field_settings

    settings = field_settings(field_config)
    rep = settings.repertoire_id
    archive = ExperienceArchive(settings.archive_root, rep, _n_policies(settings))
    n_before = archive.n_experiences
    reports, errors = [], []

    def robot(i: int) -> None:
        try:
            with FieldClient(server.url) as client:
                s = client.open(f"robot-c{i:02d}", "rte", rep, seed=i)
                pose = np.zeros(3)
                for k in range(3):
                    d = s.act(pose, [0.5, 0.5])
                    row = s.observe(d.policy_id, [0.01 * i, 0.0, 0.0], pose, 3.0 * (k + 1))
                    pose = np.array([row["end_x"], row["end_y"], row["end_yaw"]])
                reports.append(s.close())
        except Exception as err:  # reported below
            errors.append(repr(err))

    threads = [threading.Thread(target=robot, args=(i,)) for i in range(16)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    assert len(reports) == 16 and all(r["archived"] for r in reports)
    assert archive.n_experiences == n_before + 16


def test_bad_requests_get_a_4xx_that_says_what_to_fix_and_change_nothing(field_config, tmp_path):
    from fastapi.testclient import TestClient

    from clusterte.field import FieldSessions, create_app
    from flows.field import field_settings

    settings = replace(field_settings(field_config), state_dir=tmp_path / "state")
    sessions = FieldSessions(settings)
    app = TestClient(create_app(sessions, token="s3cret"))
    auth = {"Authorization": "Bearer s3cret"}
    assert app.get("/health").status_code == 401
    assert app.get("/health", headers={"Authorization": "Bearer nope"}).status_code == 401
    assert app.get("/health", headers=auth).json()["status"] == "ok"
    rep = settings.repertoire_id

    def post(path, body=None):
        return app.post(path, json=body, headers=auth)

    r = post("/sessions", {"robot_id": "r1", "method": "proposed", "repertoire_id": "other"})
    assert r.status_code == 409 and "load this service's repertoire" in r.json()["detail"]
    r = post("/sessions", {"robot_id": "r1", "method": "oracle", "repertoire_id": rep})
    assert r.status_code == 422 and "unknown field method" in r.json()["detail"]
    r = post(
        "/sessions", {"robot_id": "r1", "method": "proposed", "repertoire_id": rep, "model": 99}
    )
    assert r.status_code == 404 and "available" in r.json()["detail"]
    assert post("/sessions/nope/act", {"pose": [0, 0, 0], "target": [0.5, 0]}).status_code == 404
    # A huge bad value is named, not echoed (issue #32: a 5 MB robot_id wrote 5 MB of log).
    huge = "x" * 1_000_000
    for body in (
        {"robot_id": huge, "method": "proposed", "repertoire_id": rep},
        {"robot_id": "r1", "method": huge, "repertoire_id": rep},
        {"robot_id": "r1", "repertoire_id": rep, huge: 1},
    ):
        r = post("/sessions", body)
        assert r.status_code == 422 and len(r.text) < 2000, r.text[:200]
        assert "characters)" in r.text
    r = post(f"/sessions/{huge[:8000]}/act", {"pose": [0, 0, 0], "target": [0.5, 0]})
    assert r.status_code == 404 and len(r.text) < 2000

    sid = post("/sessions", {"robot_id": "r1", "method": "proposed", "repertoire_id": rep}).json()[
        "session_id"
    ]
    state = lambda: app.get(f"/sessions/{sid}", headers=auth).json()  # noqa: E731
    journal = settings.state_dir / "sessions" / sid / "journal.jsonl"
    before = (state(), journal.read_bytes())
    obs = {"policy_id": 0, "outcome": [0.1, 0, 0], "start_pose": [0, 0, 0], "time": 3.0}
    r = post(f"/sessions/{sid}/observe", obs)
    assert r.status_code == 409 and "observe without act" in r.json()["detail"]
    bad_json = app.post(
        f"/sessions/{sid}/act",
        content=b'{"pose": [0, NaN, 0], "target": [0.5, 0]}',
        headers={**auth, "Content-Type": "application/json"},
    )
    assert bad_json.status_code == 422 and "body.pose.1" in bad_json.json()["detail"]
    r = post(f"/sessions/{sid}/act", {"pose": [0, 0, 0], "target": [9.0, 0]})
    assert r.status_code == 422 and "outside the arena" in r.json()["detail"]
    assert post(f"/sessions/{sid}/act", {"pose": [0, 0], "target": [0.5, 0]}).status_code == 422
    assert (state(), journal.read_bytes()) == before

    d = post(f"/sessions/{sid}/act", {"pose": [0, 0, 0], "target": [0.5, 0]}).json()
    assert post(f"/sessions/{sid}/act", {"pose": [0, 0, 0], "target": [0.5, 0]}).json() == d
    before = (state(), journal.read_bytes())
    other = (d["policy_id"] + 1) % sessions.context.K
    for body, status, words in [
        ({**obs, "policy_id": other}, 422, "was not chosen"),
        (
            {**obs, "policy_id": d["policy_id"], "outcome": [50.0, 0, 0]},
            422,
            "archive would reject",
        ),
        ({**obs, "policy_id": d["policy_id"], "start_pose": [0.1, 0, 0]}, 422, "differs from"),
    ]:
        r = post(f"/sessions/{sid}/observe", body)
        assert r.status_code == status and words in r.json()["detail"], r.json()
    assert post(f"/sessions/{sid}/close").status_code == 409  # an action is pending
    assert (state(), journal.read_bytes()) == before
    row = post(f"/sessions/{sid}/observe", {**obs, "policy_id": d["policy_id"]}).json()
    assert row["step"] == 0
    assert post(f"/sessions/{sid}/close").json()["archived"]
    r = post(f"/sessions/{sid}/act", {"pose": [0, 0, 0], "target": [0.5, 0]})
    assert r.status_code == 410 and "closed" in r.json()["detail"]
    assert "/sessions/{session_id}/act" in app.get("/openapi.json").json()["paths"]


def test_off_loopback_the_service_needs_a_token(field_config, monkeypatch):
    from flows.field import serve

    monkeypatch.delenv("CLUSTERTE_TOKEN", raising=False)
    with pytest.raises(SystemExit, match="set CLUSTERTE_TOKEN"):
        serve(field_config, "0.0.0.0", free_port())


def test_an_act_on_a_session_busy_elsewhere_waits_off_the_event_loop(field_config, tmp_path):
    """Act and observe run on the event loop; one whose session another request holds (a
    close in a worker thread) waits in the thread pool, and health answers meanwhile."""
    from fastapi.testclient import TestClient

    from clusterte.field import FieldSessions, create_app
    from clusterte.field._sessions import SessionBusy
    from flows.field import field_settings

    settings = replace(field_settings(field_config), state_dir=tmp_path / "state")
    sessions = FieldSessions(settings)
    sid = sessions.open(
        robot_id="r1", method="rte", repertoire_id=settings.repertoire_id, model="current"
    )["session_id"]
    live = sessions._get(sid)
    live.lock = _WatchedLock()
    with TestClient(create_app(sessions)) as app:
        live.lock.acquire()
        with pytest.raises(SessionBusy):
            sessions.act(sid, [0, 0, 0], [0.5, 0], wait=False)
        answer = {}
        body = {"pose": [0, 0, 0], "target": [0.5, 0]}
        worker = threading.Thread(
            target=lambda: answer.setdefault("act", app.post(f"/sessions/{sid}/act", json=body))
        )
        worker.start()
        assert live.lock.waiting.wait(timeout=60)  # the act waits for the lock, in the pool
        assert app.get("/health").json()["open_sessions"] == 1  # and the loop answers
        assert "act" not in answer
        live.lock.release()
        worker.join(timeout=60)
        assert answer["act"].status_code == 200 and answer["act"].json()["step"] == 0


class _WatchedLock:
    """A lock that says when someone waits for it."""

    def __init__(self) -> None:
        self._lock, self.waiting = threading.Lock(), threading.Event()

    def acquire(self, blocking: bool = True) -> bool:
        if blocking and self._lock.locked():
            self.waiting.set()
        return self._lock.acquire(blocking)

    def release(self) -> None:
        self._lock.release()

    def __enter__(self):
        self.acquire()
        return self

    def __exit__(self, *exc) -> None:
        self.release()


def test_field_sim_runs_robots_concurrently_and_each_equals_its_in_process_episode(
    server, field_config, repo, tmp_path
):
    """`clusterte field-sim --concurrency 3` (issue #32): three robots at once, paced, over
    HTTP; each episode bit for bit its in-process twin, each close archived."""
    from clusterte.model_store import ModelStore
    from flows.field import field_jobs, field_settings

    out = tmp_path / "steps.parquet"
    cmd = [sys.executable, "-c", SERVE, "field-sim", field_config, "--url", server.url]
    cmd += ["--robots", "3", "--concurrency", "3", "--action-seconds", "0.01", "--first", "300000"]
    cmd += ["--out", str(out)]
    env = {k: v for k, v in os.environ.items() if k != "CLUSTERTE_TOKEN"}
    proc = subprocess.run(cmd, cwd=repo, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert proc.stdout.count("archived: True") == 3
    steps = pd.read_parquet(out)
    settings = field_settings(field_config)
    store = ModelStore(settings.models_root)
    jobs, _ = field_jobs(field_config, 3, "proposed", first=300_000)
    for job in jobs:
        remote = steps[steps["robot_id"] == job.robot_id]
        same_episode(remote, in_process(job, store.path(store.latest_version())))
