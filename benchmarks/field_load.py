"""The field service under a fleet's load (issue #32): concurrent robots against 0, 1, 2, ...
planning workers of a real ``clusterte serve``.

Needs a config whose pipeline ran (``make run``). Per worker count, one service (a subprocess,
``--workers N``; 0: planning in the service's process) on a copy of the config's archive (the
fake robots never reach the fleet's), and three phases of fake robots: each opens a session
and, per action, acts, "executes" the decision (moves by its predicted outcome, which the
archive's bounds accept), observes, and closes at the end (every close must be archived; the
archive's count is checked).

* ``paced``: ``--robots`` robots at once, each waiting ``--action-seconds`` per action like a
  real robot (starts staggered over one action): act latency at the client (request to
  answer) p50 / p95 / p99, and the service's own (request received to answer sent, from its
  ``/metrics`` histogram, Prometheus' ``histogram_quantile``: without the time the fake
  robots' process, on the same cores, took to send and read), acts/s, errors.
* ``saturated``: ``--saturate`` robots back to back (no pause), ``--saturate-acts`` actions
  each: the throughput the workers give (the ratio of each worker count's acts/s to one
  worker's, in the same run).
* ``memory``: the service's resident memory (front and workers) before and after opening
  ``--live`` sessions (``--observe`` observed actions and one more act each): MB per open
  session.

Then ``--abandon`` sessions are opened the same way and never closed, on a service with short
eviction and expiry times: peak resident memory, and after the expiry how many were closed by
the service (archived, if they observed an action, or dropped by the documented rule) -- none
may be left open or lost. The time to rebuild an evicted session from a ``--acts``-action
journal is measured on the same service.

    python benchmarks/field_load.py --config configs/quick.yaml --workers 1 2
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import random
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
import flows  # noqa: E402,F401, I001  (portable numerics before numpy's first use)
import httpx  # noqa: E402
import numpy as np  # noqa: E402
import psutil  # noqa: E402
from clusterte.methods import HEADLINE  # noqa: E402
from benchmarks._results import jsonable, machine_info, write_json_atomic  # noqa: E402
from clusterte.archive import ExperienceArchive  # noqa: E402
from flows.field import field_settings  # noqa: E402

SERVE = "import sys; from flows.cli import main; sys.exit(main())"
TARGETS = [[0.8, 0.6], [-0.7, 0.8], [-0.6, -0.9], [0.9, -0.5]]


class Service:
    """``clusterte serve`` in a subprocess, on a copy of the config's archive."""

    def __init__(self, config: str, workers: int, work: Path, *extra: str) -> None:
        self.config, self.workers, self.work = config, workers, work
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            self.port = s.getsockname()[1]
        self.url = f"http://127.0.0.1:{self.port}"
        self.archive = work / "archive"
        shutil.copytree(field_settings(config).archive_root, self.archive)
        self.log = work / "serve.log"
        cmd = [sys.executable, "-c", SERVE, "serve", config, "--port", str(self.port)]
        cmd += ["--workers", str(workers), "--state-dir", str(work / "state")]
        cmd += ["--archive-root", str(self.archive), *extra]
        env = {k: v for k, v in os.environ.items() if k != "CLUSTERTE_TOKEN"}
        with open(self.log, "w") as log:
            self.proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=log, stderr=log)
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"serve exited: {self.log.read_text()[-3000:]}")
            try:
                self.health = httpx.get(f"{self.url}/health", timeout=5).json()
                if self.health.get("workers") == workers:
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.5)
        raise RuntimeError(f"serve did not answer: {self.log.read_text()[-3000:]}")

    def rss_mb(self) -> float:
        """Resident memory of the service's process tree (front, workers), MB."""
        procs = [psutil.Process(self.proc.pid)]
        procs += procs[0].children(recursive=True)
        total = 0
        for p in procs:
            with contextlib.suppress(psutil.NoSuchProcess):
                total += p.memory_info().rss
        return total / 1e6

    def archived(self) -> int:
        rep = self.health["repertoire_id"]
        return ExperienceArchive(self.archive, rep, self.health["n_policies"]).n_experiences

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


class Load:
    """Fake robots over one HTTP connection pool; latencies and errors of every request."""

    def __init__(self, url: str, repertoire_id: str, method: str, concurrency: int) -> None:
        limits = httpx.Limits(max_connections=concurrency + 4, max_keepalive_connections=None)
        self.http = httpx.AsyncClient(
            base_url=url, timeout=120, limits=limits, follow_redirects=True
        )
        self.urls: dict[str, str] = {}  # session -> the worker that plans it (behind a front)
        self.rep, self.method = repertoire_id, method
        self.act_seconds: list[float] = []
        self.errors: list[str] = []
        self.closed: list[dict] = []

    async def post(self, path: str, body: dict | None = None) -> dict | None:
        try:
            r = await self.http.post(path, json=body)
        except httpx.HTTPError as err:
            self.errors.append(f"{path}: {type(err).__name__}")
            return None
        if r.status_code >= 300:
            self.errors.append(f"{path}: {r.status_code} {r.text[:200]}")
            return None
        return r.json()

    async def open(self, name: str, seed: int) -> str | None:
        body = {"robot_id": name, "method": self.method, "repertoire_id": self.rep, "seed": seed}
        record = await self.post("/sessions", body)
        if record is None:
            return None
        self.urls[record["session_id"]] = record.get("url", "")
        return record["session_id"]

    def at(self, sid: str, suffix: str) -> str:
        return f"{self.urls.get(sid, '')}/sessions/{sid}{suffix}"

    async def act(self, sid: str, pose, target) -> dict | None:
        t0 = time.perf_counter()
        d = await self.post(self.at(sid, "/act"), {"pose": pose, "target": target})
        if d is not None:
            self.act_seconds.append(time.perf_counter() - t0)
        return d

    async def robot(self, i: int, acts: int, pause: float, delay: float, close=True) -> None:
        await asyncio.sleep(delay)
        sid = await self.open(f"load-{i:05d}", i)
        if sid is None:
            return
        pose = [0.0, 0.0, 0.0]
        for k in range(acts):
            d = await self.act(sid, pose, TARGETS[(i + k // 4) % len(TARGETS)])
            if d is None:
                return
            m = d["prediction"]["mean"]
            c, s = np.cos(pose[2]), np.sin(pose[2])
            end = [pose[0] + c * m[0] - s * m[1], pose[1] + s * m[0] + c * m[1], pose[2] + m[2]]
            end = [float(np.clip(end[0], -1.2, 1.2)), float(np.clip(end[1], -1.2, 1.2)), end[2]]
            end[2] = float((end[2] + np.pi) % (2 * np.pi) - np.pi)
            body = {
                "policy_id": d["policy_id"],
                "outcome": m,
                "start_pose": pose,
                "time": 3.0 * (k + 1),
                "end_pose": end,
                "step": d["step"],
            }
            if await self.post(self.at(sid, "/observe"), body) is None:
                return
            pose = end
            if pause:
                await asyncio.sleep(pause)
        if close:
            report = await self.post(self.at(sid, "/close"))
            if report is not None:
                self.closed.append(report)

    async def aclose(self) -> None:
        await self.http.aclose()


def _percentiles(seconds: list[float]) -> dict:
    if not seconds:
        return {"p50_ms": None, "p95_ms": None, "p99_ms": None, "max_ms": None}
    ms = 1e3 * np.asarray(seconds)
    return {
        "p50_ms": float(np.percentile(ms, 50)),
        "p95_ms": float(np.percentile(ms, 95)),
        "p99_ms": float(np.percentile(ms, 99)),
        "max_ms": float(ms.max()),
    }


ACT_ROUTE = "/sessions/{session_id}/act"


def scrape(url: str) -> str:
    """The service's ``/metrics`` text (behind a front: every worker's, labelled)."""
    return httpx.get(f"{url}/metrics", timeout=60).text


def act_buckets(metrics: str) -> dict[float, float]:
    """Cumulative counts of the service's own act latency histogram (every worker's summed) in
    a ``/metrics`` text: upper bound (s) -> acts at most that long, from request received to
    answer sent."""
    counts: dict[float, float] = {}
    for line in metrics.splitlines():
        if not line.startswith("clusterte_field_request_seconds_bucket{") or ACT_ROUTE not in line:
            continue
        labels, _, value = line.rpartition(" ")
        le = labels.split('le="', 1)[1].split('"', 1)[0]
        bound = float("inf") if le == "+Inf" else float(le)
        counts[bound] = counts.get(bound, 0.0) + float(value)
    return counts


#: The session gauges each phase reports the change of (``/metrics``, summed over workers).
CHURN = ("evicted_sessions", "rebuilt_sessions", "over_budget_requests")


def session_gauges(metrics: str, names=CHURN) -> dict[str, float]:
    """The session gauges in a ``/metrics`` text, summed over the workers (each line labelled
    with its ``worker`` behind a front); a gauge no worker reported is absent."""
    found: dict[str, float] = {}
    for line in metrics.splitlines():
        for name in names:
            if line.startswith((f"clusterte_field_{name} ", f"clusterte_field_{name}{{")):
                found[name] = found.get(name, 0.0) + float(line.rpartition(" ")[2])
    return found


def histogram_quantile(q: float, before: dict, after: dict) -> float | None:
    """Prometheus' histogram_quantile of the acts between two snapshots (linear within a
    bucket), in ms."""
    bounds = sorted(after)
    cum = [after[b] - before.get(b, 0.0) for b in bounds]
    if not cum or cum[-1] <= 0:
        return None
    rank, lower, prev = q * cum[-1], 0.0, 0.0
    for bound, c in zip(bounds, cum, strict=True):
        if c >= rank:
            if bound == float("inf"):
                return 1e3 * lower
            return 1e3 * (lower + (bound - lower) * (rank - prev) / max(c - prev, 1e-12))
        lower, prev = bound, c
    return 1e3 * lower


async def _fleet(svc: Service, robots: int, acts: int, pause: float, first: int, method: str):
    load = Load(svc.url, svc.health["repertoire_id"], method, robots)
    rng = random.Random(first)
    n_before = svc.archived()
    before = scrape(svc.url)
    served_before, gauges_before = act_buckets(before), session_gauges(before)
    t0 = time.perf_counter()
    await asyncio.gather(
        *(
            load.robot(first + i, acts, pause, rng.uniform(0, pause) if pause else 0.0)
            for i in range(robots)
        )
    )
    wall = time.perf_counter() - t0
    await load.aclose()
    archived = svc.archived() - n_before
    after = scrape(svc.url)
    served, gauges = act_buckets(after), session_gauges(after)
    # Sessions evicted (over the byte or count budget) and rebuilt from their journals during
    # the phase: a rebuild replays its plans, so a phase that evicts measures the budget too.
    churn = {
        k: gauges[k] - gauges_before[k] if k in gauges and k in gauges_before else None
        for k in CHURN
    }
    return {
        "robots": robots,
        "acts": len(load.act_seconds),
        "wall_seconds": wall,
        "acts_per_second": len(load.act_seconds) / wall,
        **_percentiles(load.act_seconds),
        "service_p50_ms": histogram_quantile(0.5, served_before, served),
        "service_p95_ms": histogram_quantile(0.95, served_before, served),
        "service_p99_ms": histogram_quantile(0.99, served_before, served),
        "errors": len(load.errors),
        "error_examples": load.errors[:5],
        "evicted": churn["evicted_sessions"],
        "rebuilt": churn["rebuilt_sessions"],
        "over_budget_requests": churn["over_budget_requests"],
        "closed": len(load.closed),
        "closed_archived": sum(bool(r.get("archived")) for r in load.closed),
        "archive_added": archived,
    }


async def _open_many(
    svc: Service, n: int, first: int, method: str, observe: int = 0, concurrency: int = 16
):
    """``n`` sessions, never closed: each observes ``observe`` actions, then acts once more."""
    load = Load(svc.url, svc.health["repertoire_id"], method, concurrency)
    gate = asyncio.Semaphore(concurrency)

    async def one(i: int) -> None:
        async with gate:
            sid = await load.open(f"gone-{i:05d}", i)
            pose, target = [0.0, 0.0, 0.0], TARGETS[i % len(TARGETS)]
            for k in range(observe + 1):
                d = None if sid is None else await load.act(sid, pose, target)
                if d is None or k == observe:
                    return
                body = {"policy_id": d["policy_id"], "outcome": d["prediction"]["mean"]}
                body |= {"start_pose": pose, "time": 3.0 * (k + 1), "step": d["step"]}
                row = await load.post(load.at(sid, "/observe"), body)
                if row is None:
                    return
                pose = [row["end_x"], row["end_y"], row["end_yaw"]]

    await asyncio.gather(*(one(first + i) for i in range(n)))
    await load.aclose()
    return load


def run_workers(args, workers: int) -> dict:
    with tempfile.TemporaryDirectory(prefix=f"field-load-{workers}-") as tmp:
        svc = Service(args.config, workers, Path(tmp), *_limits(args))
        try:
            row = {"workers": workers, "rss_start_mb": svc.rss_mb()}
            pace = args.action_seconds
            row["paced"] = asyncio.run(_fleet(svc, args.robots, args.acts, pace, 0, args.method))
            row["saturated"] = asyncio.run(
                _fleet(svc, args.saturate, args.saturate_acts, 0.0, 10_000, args.method)
            )
            before = svc.rss_mb()
            load = asyncio.run(_open_many(svc, args.live, 20_000, args.method, args.observe))
            after = svc.rss_mb()
            row["memory"] = {
                "sessions": args.live,
                "observed_each": args.observe,
                "errors": len(load.errors),
                "rss_before_mb": before,
                "rss_after_mb": after,
                "mb_per_session": (after - before) / args.live,
            }
            return row
        finally:
            svc.stop()


async def _abandon(svc: Service, args) -> dict:
    peak = svc.rss_mb()
    load = Load(svc.url, svc.health["repertoire_id"], args.method, 16)
    # A session with a whole episode, for the rebuild after its eviction.
    sid = await load.open("rebuild-00000", 7)
    pose = [0.0, 0.0, 0.0]
    for k in range(args.acts):
        d = await load.act(sid, pose, TARGETS[0])
        body = {"policy_id": d["policy_id"], "outcome": d["prediction"]["mean"]}
        body |= {"start_pose": pose, "time": 3.0 * (k + 1), "step": d["step"]}
        row = await load.post(load.at(sid, "/observe"), body)
        pose = [row["end_x"], row["end_y"], row["end_yaw"]]
    t0 = time.perf_counter()
    opened = await _open_many(svc, args.abandon, 30_000, args.method, args.observe)
    open_seconds = time.perf_counter() - t0
    peak = max(peak, svc.rss_mb())
    # Evicted by now (or soon): the next request rebuilds it from its journal.
    await asyncio.sleep(args.evict_after * 1.5)
    t0 = time.perf_counter()
    await load.act(sid, pose, TARGETS[1])
    rebuild_ms = 1e3 * (time.perf_counter() - t0)
    t0 = time.perf_counter()
    r = await load.http.get(load.at(sid, ""))
    warm_ms = 1e3 * (time.perf_counter() - t0)
    assert r.status_code == 200
    deadline = time.monotonic() + args.expire_after * 4 + 600
    while time.monotonic() < deadline:
        peak = max(peak, svc.rss_mb())
        open_now = (await load.http.get("/health")).json()["open_sessions"]
        if open_now == 0:
            break
        await asyncio.sleep(2)
    expired_after = time.perf_counter() - t0
    await load.aclose()
    sessions = Path(svc.work) / "state" / "sessions"
    reports = [
        json.loads((d / "closed.json").read_text())
        for d in sessions.iterdir()
        if (d / "closed.json").is_file()
    ]
    n_sessions = sum(1 for d in sessions.iterdir() if (d / "open.json").is_file())
    return {
        "sessions": args.abandon,
        "observed_each": args.observe,
        "max_live_mb": args.max_live_mb,
        "open_errors": len(opened.errors),
        "open_seconds": open_seconds,
        "rss_peak_mb": peak,
        "rss_end_mb": svc.rss_mb(),
        "journaled": n_sessions,
        "left_open": n_sessions - len(reports),
        "expired": sum(bool(r.get("expired")) for r in reports),
        "expired_archived": sum(bool(r.get("expired") and r["archived"]) for r in reports),
        "expired_dropped": sum(bool(r.get("expired") and not r["archived"]) for r in reports),
        "seconds_to_expire_all": expired_after,
        "rebuild_ms": rebuild_ms,
        "rebuild_steps": args.acts,
        "warm_request_ms": warm_ms,
    }


def _limits(args) -> list[str]:
    return [] if args.max_live_mb is None else ["--max-live-mb", str(args.max_live_mb)]


def run_abandon(args, workers: int) -> dict:
    with tempfile.TemporaryDirectory(prefix="field-abandon-") as tmp:
        extra = ["--evict-after", str(args.evict_after), "--expire-after", str(args.expire_after)]
        svc = Service(args.config, workers, Path(tmp), *extra, *_limits(args))
        try:
            return {"workers": workers, **asyncio.run(_abandon(svc, args))}
        finally:
            svc.stop()


def _count(value: float | None) -> str:
    return "?" if value is None else f"{value:.0f}"


def table(rows: list[dict], ref: dict | None) -> str:
    head = (
        "| workers | paced acts/s | p50 ms | p95 ms | p99 ms | service p50 / p95 ms | errors "
        "| closes archived | saturated acts/s | ratio to 1 worker | evicted paced / saturated "
        "| MB / open session |"
    )
    out = [head, "|" + "---|" * 12]
    for r in rows:
        p, s, m = r["paced"], r["saturated"], r["memory"]
        ratio = s["acts_per_second"] / ref["saturated"]["acts_per_second"] if ref else None
        out.append(
            f"| {r['workers']} | {p['acts_per_second']:.1f} | {p['p50_ms']:.0f} | "
            f"{p['p95_ms']:.0f} | {p['p99_ms']:.0f} | {p['service_p50_ms']:.0f} / "
            f"{p['service_p95_ms']:.0f} | {p['errors'] + s['errors']} | "
            f"{p['archive_added']}/{p['robots']} | {s['acts_per_second']:.1f} | "
            + (f"{ratio:.2f}" if ratio is not None else "-")
            + f" | {_count(p.get('evicted'))} / {_count(s.get('evicted'))}"
            + f" | {m['mb_per_session']:.2f} |"
        )
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="configs/quick.yaml")
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2], help="0: in process")
    ap.add_argument("--method", default=HEADLINE)
    ap.add_argument("--robots", type=int, default=64, help="paced robots at once")
    ap.add_argument("--acts", type=int, default=12, help="actions per robot")
    ap.add_argument("--action-seconds", type=float, default=3.0)
    ap.add_argument("--saturate", type=int, default=16, help="unpaced robots at once")
    ap.add_argument(
        "--saturate-acts",
        type=int,
        default=48,
        help="actions per unpaced robot: a phase long enough for the workers' steady "
        "throughput (with 12 it lasted about 6 s on 2 workers, much of it the start and the end)",
    )
    ap.add_argument("--live", type=int, default=48, help="sessions opened for MB/session")
    ap.add_argument("--abandon", type=int, default=1000, help="0: skip the abandonment phase")
    ap.add_argument(
        "--abandon-workers", type=int, nargs="+", help="worker counts (default: the largest)"
    )
    ap.add_argument(
        "--observe",
        type=int,
        default=0,
        help="actions each memory-phase and abandoned session observes before its last act "
        "(0: one act, nothing observed: the sessions share their method's agent)",
    )
    ap.add_argument("--max-live-mb", type=float, help="the service's (default: its default)")
    ap.add_argument("--evict-after", type=float, default=10.0)
    ap.add_argument("--expire-after", type=float, default=30.0)
    ap.add_argument("--out", default="benchmarks/results/field_load.json")
    args = ap.parse_args()
    machine = machine_info()
    rows = []
    for w in args.workers:
        print(f"{w} workers ...", flush=True)
        rows.append(run_workers(args, w))
        print(json.dumps(jsonable(rows[-1]), indent=1), flush=True)
    ref = next((r for r in rows if r["workers"] == 1), None)
    for r in rows:
        if ref is not None:
            r["saturated_ratio_to_1_worker"] = (
                r["saturated"]["acts_per_second"] / ref["saturated"]["acts_per_second"]
            )
    abandon = []
    if args.abandon:
        for w in args.abandon_workers or [max(args.workers)]:
            print(f"abandonment: {args.abandon} sessions on {w} workers ...", flush=True)
            abandon.append(run_abandon(args, w))
    result = {
        "benchmark": "field_load",
        "config": args.config,
        "settings": {k: v for k, v in vars(args).items() if k not in ("out",)},
        "machine": machine,
        "rows": rows,
        "abandon": abandon,
    }
    write_json_atomic(args.out, jsonable(result))
    print(table(rows, ref))
    for a in abandon:
        print(
            f"\nabandoned {a['sessions']} sessions ({a['observed_each']} observed actions each) "
            f"on {a['workers']} workers: peak RSS "
            f"{a['rss_peak_mb']:.0f} MB; after the expiry {a['left_open']} left open, "
            f"{a['expired_archived']} archived, {a['expired_dropped']} dropped "
            f"({a['seconds_to_expire_all']:.0f} s); rebuild of a {a['rebuild_steps']}-action "
            f"session {a['rebuild_ms']:.0f} ms (warm request {a['warm_request_ms']:.0f} ms)"
        )
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
