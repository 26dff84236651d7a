"""The field loop (issue #24) on the smoke pipeline's outputs: the service in a real process,
robots over HTTP, the archive, the re-clustering and the model pinning."""

from __future__ import annotations

import os
import shutil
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

pytestmark = pytest.mark.slow

SERVE = "import sys; from flows.cli import main; sys.exit(main())"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """``clusterte serve`` in a subprocess."""

    def __init__(
        self,
        config: str,
        state_dir: Path,
        repo: Path,
        *extra: str,
        scheme: str = "http",
        verify: bool | str = True,
        token: str | None = None,
    ) -> None:
        self.config, self.state_dir, self.repo, self.extra = config, state_dir, repo, extra
        self.port = free_port()
        self.url = f"{scheme}://127.0.0.1:{self.port}"
        self.verify, self.token = verify, token
        self.log = state_dir.parent / f"serve-{self.port}.log"
        self.proc: subprocess.Popen | None = None

    def start(self) -> Server:
        from clusterte.field import FieldClient

        self.state_dir.parent.mkdir(parents=True, exist_ok=True)
        cmd = [sys.executable, "-c", SERVE, "serve", self.config, "--port", str(self.port)]
        cmd += ["--state-dir", str(self.state_dir), *self.extra]
        env = {k: v for k, v in os.environ.items() if k != "CLUSTERTE_TOKEN"}
        if self.token:
            env["CLUSTERTE_TOKEN"] = self.token
        with open(self.log, "a") as log:
            self.proc = subprocess.Popen(
                cmd, cwd=self.repo, env=env, stdout=log, stderr=subprocess.STDOUT
            )
        with FieldClient(
            self.url, self.token, retry_window=0, timeout=5, verify=self.verify
        ) as client:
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


@pytest.mark.extended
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


@pytest.mark.extended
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


@pytest.mark.extended
def test_field_sim_runs_robots_concurrently_and_each_equals_its_in_process_episode(
    server, field_config, repo, tmp_path
):
    """`clusterte field-sim --concurrency 3` (issue #32): three robots at once, paced, over
    HTTP; each episode bit for bit its in-process twin, each close archived."""
    from clusterte.methods import HEADLINE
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
    jobs, _ = field_jobs(field_config, 3, HEADLINE, first=300_000)  # field-sim's default
    for job in jobs:
        remote = steps[steps["robot_id"] == job.robot_id]
        same_episode(remote, in_process(job, store.path(store.latest_version())))


# -- at fleet scale (issue #32) -------------------------------------------------------------


def _drive(sessions, sid: str, k: int, pose: list[float]) -> list[float]:
    """One act and its observe (the robot moves by the predicted outcome); the end pose."""
    d = sessions.act(sid, pose, [0.5, 0.5])
    m = d["prediction"]["mean"]
    row = sessions.observe(sid, d["policy_id"], m, pose, 3.0 * (k + 1), step=d["step"])
    return [row["end_x"], row["end_y"], row["end_yaw"]]


def _paired_sessions(ref, other, repertoire_id: str, n: int = 4) -> list:
    """``n`` robots opened on both services: (ref id, other id, ref pose, other pose)."""
    pairs = []
    for i in range(n):
        a = ref.open(f"r{i}", "proposed", repertoire_id, seed=i)["session_id"]
        b = other.open(f"r{i}", "proposed", repertoire_id, seed=i)["session_id"]
        pairs.append((a, b, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]))
    return pairs


def _steps(sessions, sid: str) -> pd.DataFrame:
    return sessions.steps(sid).drop(columns=["plan_seconds"])


def test_evicted_and_shared_sessions_replay_to_the_same_episodes(field_config, tmp_path):
    """Beyond max_live the least recently used session leaves memory and comes back from its
    journal; two FieldSessions on one state directory (two workers) take turns on one session:
    every episode equals the one a single unbounded process plans."""
    from clusterte.field import FieldSessions
    from flows.field import field_settings

    base = field_settings(field_config)
    ref = FieldSessions(replace(base, state_dir=tmp_path / "ref"))
    strict = {"max_live": 2, "keep_active": 0}  # evict whatever is least recently used
    tight = FieldSessions(replace(base, state_dir=tmp_path / "tight", **strict))
    other = FieldSessions(replace(base, state_dir=tmp_path / "tight", **strict))
    rep = base.repertoire_id
    pairs = _paired_sessions(ref, tight, rep)
    for k in range(3):
        for n, (a, b, pa, pb) in enumerate(pairs):
            # the last session alternates between the two processes, step by step
            owner = other if n == 3 and k % 2 else tight
            pairs[n] = (a, b, _drive(ref, a, k, pa), _drive(owner, b, k, pb))
    for a, b, _, _ in pairs:
        pd.testing.assert_frame_equal(_steps(ref, a), _steps(tight, b), check_exact=True)
    stats = tight.stats()
    assert stats["live"] <= 2 and stats["evicted"] >= 6 and stats["rebuilt"] >= 6
    assert stats["rebuild_seconds"] > 0
    assert other.stats()["rebuilt"] == 1  # it replayed the journal for its one turn


def test_sessions_share_their_prior_until_they_observe_and_memory_is_bounded_in_bytes(
    field_config, tmp_path
):
    """Sessions of one method share one agent until their first observe (a session that only
    acted owns no GP state); beyond max_live_mb of their own arrays the least recently used
    leave memory; every episode equals the one an unbounded process plans."""
    from clusterte.field import FieldSessions
    from flows.field import field_settings

    base = field_settings(field_config)
    ref = FieldSessions(replace(base, state_dir=tmp_path / "ref"))
    rep = base.repertoire_id
    probe = FieldSessions(replace(base, state_dir=tmp_path / "probe"))
    sid = probe.open("p0", "proposed", rep)["session_id"]
    probe.act(sid, [0.0, 0.0, 0.0], [0.5, 0.5])
    acted = probe.stats()
    _drive(probe, sid, 0, [0.0, 0.0, 0.0])  # the same act again (a retry), then its observe
    observed = probe.stats()
    assert acted["templates"] == 1 and acted["template_bytes"] > 0
    assert acted["live_bytes"] < 0.01 * acted["template_bytes"]  # its log, no GP state
    assert observed["live_bytes"] > 0.05 * observed["template_bytes"]  # its own posterior
    # room for two observed sessions, not three
    budget = 2.5 * observed["live_bytes"] / 1e6
    tight = FieldSessions(
        replace(base, state_dir=tmp_path / "tight", max_live_mb=budget, keep_active=0)
    )
    pairs = _paired_sessions(ref, tight, rep)
    assert tight.stats()["live"] == 4  # not observed yet: nothing of their own
    for k in range(3):
        for n, (a, b, pa, pb) in enumerate(pairs):
            pairs[n] = (a, b, _drive(ref, a, k, pa), _drive(tight, b, k, pb))
            assert tight.stats()["live_bytes"] <= max(budget * 1e6, observed["live_bytes"] * 1.5)
    for a, b, _, _ in pairs:
        pd.testing.assert_frame_equal(_steps(ref, a), _steps(tight, b), check_exact=True)
    stats = tight.stats()
    assert stats["live"] <= 2 and stats["evicted"] >= 6 and stats["rebuilt"] >= 6
    assert stats["templates"] == 1  # the rebuilt sessions forked the same template again
    with pytest.raises(ValueError, match="max_live_mb"):
        replace(base, max_live_mb=0)


def test_active_sessions_stay_in_memory_over_the_budget_until_they_idle(field_config, tmp_path):
    """Robots between two requests of an action are not evicted to make room (a fleet larger
    than the budget would rebuild at every request): memory runs over the budget, counted, and
    comes back to it once sessions idle past keep_active; episodes equal an unbounded one's."""
    from clusterte.field import FieldSessions
    from flows.field import field_settings

    base = field_settings(field_config)
    now = [0.0]
    ref = FieldSessions(replace(base, state_dir=tmp_path / "ref"))
    kept = FieldSessions(
        replace(base, state_dir=tmp_path / "kept", max_live=2, keep_active=10.0),
        clock=lambda: now[0],
    )
    rep = base.repertoire_id
    pairs = _paired_sessions(ref, kept, rep)
    for k in range(2):
        for n, (a, b, pa, pb) in enumerate(pairs):
            now[0] += 1.0  # four robots, each back within 4 s: all active
            pairs[n] = (a, b, _drive(ref, a, k, pa), _drive(kept, b, k, pb))
    stats = kept.stats()
    assert stats["live"] == 4 and stats["evicted"] == 0 and stats["rebuilt"] == 0
    assert stats["over_budget"] > 0
    now[0] += 60.0  # the others idle past keep_active: the next request brings it back to two
    a, b, pa, pb = pairs[0]
    pairs[0] = (a, b, _drive(ref, a, 2, pa), _drive(kept, b, 2, pb))
    stats = kept.stats()
    assert stats["live"] == 2 and stats["evicted"] == 2
    for a, b, _, _ in pairs:
        pd.testing.assert_frame_equal(_steps(ref, a), _steps(kept, b), check_exact=True)
    assert kept.stats()["rebuilt"] >= 2  # reading the evicted ones' steps rebuilt them
    for bad in (-1.0, float("nan"), True):
        with pytest.raises(ValueError, match="keep_active"):
            replace(base, keep_active=bad)


def test_idle_sessions_expire_archived_or_dropped_and_none_is_lost(field_config, tmp_path):
    """A robot that never closes: after expire_after its observed actions are archived (an
    unobserved one dropped), a session that observed nothing is dropped, a busy one is kept."""
    from clusterte.archive import ExperienceArchive
    from clusterte.field import FieldError, FieldSessions, open_session_ids
    from flows.field import field_settings

    archive_root = tmp_path / "archive"
    base = field_settings(field_config)
    shutil.copytree(base.archive_root, archive_root)
    now = [time.time()]
    settings = replace(
        base, state_dir=tmp_path / "state", archive_root=archive_root, expire_after=600.0
    )
    sessions = FieldSessions(settings, wall=lambda: now[0])
    rep = settings.repertoire_id
    archive = ExperienceArchive(archive_root, rep, sessions.context.K)
    n_before = archive.n_experiences
    walked = sessions.open("walked", "proposed", rep)["session_id"]
    pose = [0.0, 0.0, 0.0]
    for k in range(2):
        pose = _drive(sessions, walked, k, pose)
    sessions.act(walked, pose, [0.5, 0.5])  # never observed
    idle = sessions.open("idle", "rte", rep)["session_id"]
    sessions.act(idle, [0.0, 0.0, 0.0], [0.5, 0.5])
    fresh = sessions.open("fresh", "rte", rep)["session_id"]
    now[0] += 3600.0  # an hour later; the fresh robot was heard from ten seconds ago
    os.utime(settings.state_dir / "sessions" / fresh / "journal.jsonl", (now[0] - 10,) * 2)
    reports = {r["session_id"]: r for r in sessions.expire_idle()}
    assert set(reports) == {walked, idle}
    assert reports[walked]["archived"] and reports[walked]["n_steps"] == 2
    assert reports[walked]["pending_dropped"] == 2 and reports[walked]["expired"]
    assert not reports[idle]["archived"] and reports[idle]["pending_dropped"] == 0
    assert archive.n_experiences == n_before + 1
    assert walked in set(archive.experience_ids())
    assert open_session_ids(settings.state_dir) == [fresh]
    with pytest.raises(FieldError) as err:
        sessions.act(walked, pose, [0.5, 0.5])
    assert err.value.status == 410
    assert sessions.close(walked) == reports[walked]  # the report, as a close answers it
    assert sessions.expire_idle() == []  # idempotent


def test_field_errors_cross_processes_and_bad_limits_are_refused(field_config):
    import pickle

    from clusterte.field import FieldError
    from flows.field import field_settings

    err = pickle.loads(pickle.dumps(FieldError(410, "closed")))
    assert (err.status, err.message) == (410, "closed")
    base = field_settings(field_config)
    for bad in ({"max_live": 0}, {"evict_after": 0}, {"expire_after": float("nan")}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            replace(base, **bad)


def test_metrics_and_workers_say_what_the_service_did(field_config, tmp_path):
    from fastapi.testclient import TestClient

    from clusterte.field import FieldSessions, create_app
    from flows.field import field_settings

    settings = replace(field_settings(field_config), state_dir=tmp_path / "state")
    with TestClient(create_app(FieldSessions(settings))) as app:
        rep = settings.repertoire_id
        sid = app.post(
            "/sessions", json={"robot_id": "m1", "method": "rte", "repertoire_id": rep}
        ).json()["session_id"]
        assert app.post(
            f"/sessions/{sid}/act", json={"pose": [0, 0, 0], "target": [0.5, 0]}
        ).is_success
        assert (
            app.post("/sessions/nope/act", json={"pose": [0, 0, 0], "target": [0.5, 0]}).status_code
            == 404
        )
        text = app.get("/metrics").text
        workers = app.get("/workers").json()
    assert (
        'clusterte_field_requests_total{route="/sessions/{session_id}/act",status="200"} 1.0'
        in text
    )
    assert 'clusterte_field_errors_total{status="404"} 1.0' in text
    assert "clusterte_field_open_sessions 1.0" in text
    assert "clusterte_field_live_sessions 1.0" in text
    assert "clusterte_field_plan_seconds_count 1.0" in text
    assert len(workers) == 1 and workers[0]["plans"] == 1 and workers[0]["pid"] == os.getpid()


def _self_signed(folder: Path) -> tuple[str, str]:
    """A key and certificate for 127.0.0.1 (PEM files)."""
    import datetime
    import ipaddress

    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "127.0.0.1")])
    now = datetime.datetime.now(datetime.UTC)
    cert = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=1))
        .add_extension(
            x509.SubjectAlternativeName([x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]),
            critical=False,
        )
        .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
        .sign(key, hashes.SHA256())
    )
    folder.mkdir(parents=True, exist_ok=True)
    key_path, cert_path = folder / "key.pem", folder / "cert.pem"
    key_path.write_bytes(
        key.private_bytes(
            serialization.Encoding.PEM,
            serialization.PrivateFormat.PKCS8,
            serialization.NoEncryption(),
        )
    )
    cert_path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    return str(key_path), str(cert_path)


@pytest.mark.extended
def test_a_worker_killed_under_load_hands_its_sessions_to_another(field_config, repo, tmp_path):
    """`clusterte serve --workers 2` over HTTPS: four robots at once, each redirected to its
    session's worker; one worker SIGKILLed mid-episode: its sessions continue on the other
    worker from their journals (and the front restarts it), every episode equals its in-process
    twin, every close is archived."""
    import signal

    from clusterte.archive import ExperienceArchive
    from clusterte.field import FieldClient, FieldRequestError
    from clusterte.field.robots import run_field_robot
    from clusterte.model_store import ModelStore
    from flows.field import field_jobs, field_settings

    key, cert = _self_signed(tmp_path / "tls")
    tls = ("--ssl-keyfile", key, "--ssl-certfile", cert)
    token = "fleet-secret"
    server = Server(
        field_config, tmp_path / "state", repo, "--workers", "2", *tls, scheme="https",
        verify=cert, token=token,
    ).start()  # fmt: skip
    try:
        with FieldClient(server.url, token, verify=cert) as client:
            health = client.health()
            assert health["workers"] == 2
            workers = client.request("GET", "/workers")
        with pytest.raises(Exception):  # noqa: B017  (the certificate is not trusted by default)
            FieldClient(server.url, token, retry_window=0).health()
        with pytest.raises(FieldRequestError) as refused:  # and no token, no service
            FieldClient(server.url, verify=cert, retry_window=0).health()
        assert refused.value.status == 401
        pids = {w["pid"] for w in workers}
        assert len(pids) == 2 and os.getpid() not in pids and server.proc.pid not in pids
        settings = field_settings(field_config)
        rep = settings.repertoire_id
        archive = ExperienceArchive(settings.archive_root, rep, health["n_policies"])
        n_before = archive.n_experiences
        jobs, _ = field_jobs(field_config, 4, "proposed", first=400_000)
        urls = set()
        killed, results, errors = [], {}, []

        def kill_a_worker(row: dict) -> None:
            if row["step"] == 2 and not killed:
                killed.append(sorted(pids)[0])
                os.kill(killed[0], signal.SIGKILL)

        def robot(job, on_step) -> None:
            try:
                with FieldClient(server.url, token, verify=cert) as c:
                    results[job.robot_id] = run_field_robot(job, c, rep, on_step=on_step)
                    urls.add(results[job.robot_id][1]["url"])
            except Exception as err:  # reported below
                errors.append(repr(err))

        threads = [
            threading.Thread(target=robot, args=(job, kill_a_worker if i == 0 else None))
            for i, job in enumerate(jobs)
        ]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert errors == [] and len(killed) == 1
        assert len(urls) == 2 and server.url not in urls  # robots talked to both workers
        store = ModelStore(settings.models_root)
        for job in jobs:
            steps, record = results[job.robot_id]
            assert record["closed"]["archived"]
            same_episode(steps, in_process(job, store.path(record["model_version"])))
        assert archive.n_experiences == n_before + 4
        with FieldClient(server.url, token, verify=cert) as client:
            after = client.request("GET", "/workers")
        assert killed[0] not in {w["pid"] for w in after}
        assert sum(w["rebuilt"] for w in after) >= 1  # someone replayed the lost sessions
    finally:
        server.kill()


@pytest.mark.extended
def test_dask_workers_serve_sessions_through_the_same_app(field_config, tmp_path):
    """`clusterte serve --address` (a Dask scheduler, e.g. on other machines): one session
    actor per worker; a session planned there equals the one planned in process."""
    from distributed import LocalCluster
    from fastapi.testclient import TestClient

    from clusterte.field import DaskPool, FieldSessions, create_app
    from flows.field import field_settings

    base = field_settings(field_config)
    cluster = LocalCluster(n_workers=1, threads_per_worker=1, dashboard_address=None)
    try:
        pool = DaskPool(
            replace(base, state_dir=tmp_path / "dask"), address=cluster.scheduler_address
        )
        local = FieldSessions(replace(base, state_dir=tmp_path / "local"))
        rep = base.repertoire_id
        with TestClient(create_app(pool)) as app:
            assert app.get("/health").json()["workers"] == 1
            body = {"robot_id": "d1", "method": "proposed", "repertoire_id": rep, "seed": 3}
            sid = app.post("/sessions", json=body).json()["session_id"]
            ref = local.open("d1", "proposed", rep, seed=3)["session_id"]
            pose = [0.0, 0.0, 0.0]
            for k in range(3):
                d = app.post(f"/sessions/{sid}/act", json={"pose": pose, "target": [0.5, 0.5]})
                d = d.json()
                assert d["policy_id"] == local.act(ref, pose, [0.5, 0.5])["policy_id"]
                obs = {"policy_id": d["policy_id"], "outcome": d["prediction"]["mean"]}
                obs |= {"start_pose": pose, "time": 3.0 * (k + 1), "step": d["step"]}
                row = app.post(f"/sessions/{sid}/observe", json=obs).json()
                local.observe(ref, **obs)
                pose = [row["end_x"], row["end_y"], row["end_yaw"]]
            assert app.post(f"/sessions/{sid}/close").json()["archived"]
            assert (
                app.post(
                    f"/sessions/{sid}/act", json={"pose": pose, "target": [0.5, 0.5]}
                ).status_code
                == 410
            )
            workers = app.get("/workers").json()
        assert len(workers) == 1 and workers[0]["plans"] == 3 and workers[0]["pid"] != os.getpid()
    finally:
        cluster.close()
