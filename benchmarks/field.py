"""What the field service costs a robot: act latency over HTTP against the same planning in
process (issue #24), at a config's repertoire and MCTS budget.

Needs a config whose pipeline ran. Starts ``clusterte serve`` on a free port, opens one session
per method and seed and walks a robot without physics (each policy moves it by its predicted
outcome) for ``--steps`` actions: every act is timed at the client (request to answer). The
same steps run in process on an :class:`AdaptationSession` with the same agent and seed (so the
same decisions), timed the same way.

A robot executes each action (seconds) before it asks for the next one, so its planner always
starts from an idle process; back to back, the in-process reference would plan in a warm
process the service never sees (measured: +40 % planning time after a 10 ms pause on this
machine). Both walks therefore wait ``--gap-ms`` between an observe and the next act (``0``:
back to back, also reported). Reported per method and gap: p50 and p95 of both, the service's
overhead at p95 (HTTP p95 - in-process p95), and per request the round trip minus the planning
time the service measured (what HTTP, validation and the journal add to that act).

    python benchmarks/field.py --config configs/quick.yaml --out benchmarks/results/field.json
"""

from __future__ import annotations

import argparse
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from _results import machine_info, write_json_atomic  # noqa: E402

from clusterte.adapt import AdaptationSession
from clusterte.adapt.context import AdaptationContext
from clusterte.field import FieldClient
from clusterte.methods import HEADLINE, REFERENCE, method_spec
from clusterte.model_store import ModelStore
from clusterte.priors import ClusterModel
from clusterte.seeding import episode_rng
from flows.field import field_settings

TARGETS = np.array([[0.8, 0.6], [-0.7, 0.8], [-0.6, -0.9], [0.9, -0.5]])


def walk(session, steps: int, gap: float = 0.0) -> tuple[list[float], list[float]]:
    """Act / observe ``steps`` times, idle ``gap`` seconds before each act; seconds of each
    act, and the planning time each decision reports."""
    pose, times, plans = np.zeros(3), [], []
    for k in range(steps):
        target = TARGETS[(k // 8) % len(TARGETS)]
        if gap:
            time.sleep(gap)
        t0 = time.perf_counter()
        d = session.act(pose, target)
        times.append(time.perf_counter() - t0)
        plans.append(d.plan_seconds)
        c, s = np.cos(pose[2]), np.sin(pose[2])
        m = d.mean
        end = pose + np.array([c * m[0] - s * m[1], s * m[0] + c * m[1], m[2]])
        end[:2] = np.clip(end[:2], -1.2, 1.2)
        session.observe(d.policy_id, m, pose, 3.0 * (k + 1), end)
        pose = end
    return times, plans


def _ms(values) -> np.ndarray:
    return 1e3 * np.asarray(values, dtype=float)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="configs/quick.yaml")
    ap.add_argument("--steps", type=int, default=64, help="acts per session")
    ap.add_argument("--seeds", type=int, default=3, help="sessions per method and gap")
    ap.add_argument(
        "--gap-ms",
        type=float,
        nargs="+",
        default=[50.0, 0.0],
        help="idle time before each act (the robot executing the last action)",
    )
    ap.add_argument("--methods", nargs="+", default=[REFERENCE, HEADLINE])
    ap.add_argument("--out", default="benchmarks/results/field.json")
    args = ap.parse_args()

    settings = field_settings(args.config)
    ctx = AdaptationContext.load(settings.context_path)
    store = ModelStore(settings.models_root)
    version = store.latest_version()
    model = ClusterModel.load(store.path(version)) if version is not None else None
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    state = tempfile.mkdtemp(prefix="field-bench-")
    cmd = [sys.executable, "-c", "import sys; from flows.cli import main; sys.exit(main())"]
    cmd += ["serve", args.config, "--port", str(port), "--state-dir", state]
    with open(Path(state) / "serve.log", "w") as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    rows = []
    try:
        with FieldClient(url, retry_window=0, timeout=30) as client:
            for _ in range(240):
                try:
                    client.health()
                    break
                except Exception:
                    time.sleep(0.25)
            for method in args.methods:
                for gap_ms in args.gap_ms:
                    http, plans, here = [], [], []
                    for seed in range(args.seeds):
                        remote = client.open("bench", method, settings.repertoire_id, seed=seed)
                        t, p = walk(remote, args.steps, gap_ms / 1e3)
                        http += t
                        plans += p
                        local = AdaptationSession(
                            ctx.make_agent(
                                method, model if method_spec(method).fleet_model else None
                            ),
                            ctx.params,
                            settings.arena,
                            settings.mcts,
                            episode_rng(seed, 0),
                        )
                        here += walk(local, args.steps, gap_ms / 1e3)[0]
                    row = {"method": method, "gap_ms": gap_ms, "acts": len(http)}
                    for name, t in (("http", http), ("in_process", here)):
                        row[f"{name}_p50_ms"] = float(np.percentile(_ms(t), 50))
                        row[f"{name}_p95_ms"] = float(np.percentile(_ms(t), 95))
                    row["overhead_p95_ms"] = row["http_p95_ms"] - row["in_process_p95_ms"]
                    per_request = _ms(http) - _ms(plans)
                    row["per_request_p50_ms"] = float(np.percentile(per_request, 50))
                    row["per_request_p95_ms"] = float(np.percentile(per_request, 95))
                    row["ratio_p50"] = row["http_p50_ms"] / row["in_process_p50_ms"]
                    rows.append(row)
    finally:
        proc.terminate()
        proc.wait(timeout=30)
    print(f"K = {ctx.K} policies, MCTS {settings.mcts}, model v{version}")
    print(
        f"{'method':>10} {'gap ms':>6} {'http p50':>9} {'p95':>6} {'local p50':>10} {'p95':>6} "
        f"{'+p95':>6} {'request-plan p50':>17} {'p95':>6}"
    )
    for r in rows:
        print(
            f"{r['method']:>10} {r['gap_ms']:6.0f} {r['http_p50_ms']:9.1f} {r['http_p95_ms']:6.1f} "
            f"{r['in_process_p50_ms']:10.1f} {r['in_process_p95_ms']:6.1f} "
            f"{r['overhead_p95_ms']:6.1f} {r['per_request_p50_ms']:17.1f} "
            f"{r['per_request_p95_ms']:6.1f}"
        )
    write_json_atomic(
        args.out,
        {
            "benchmark": "field",
            "config": args.config,
            "n_policies": ctx.K,
            "model_version": version,
            "steps": args.steps,
            "seeds": args.seeds,
            "rows": rows,
            "machine": machine_info(),
        },
    )
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
