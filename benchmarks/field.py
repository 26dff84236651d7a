"""What the field service costs a robot: act latency over HTTP against the same planning in
process (issue #24), at a config's repertoire and MCTS budget.

Needs a config whose pipeline ran (default quick). Starts ``clusterte serve`` on a free port,
opens one session per method and walks a robot without physics (each policy moves it by its
predicted outcome) for ``--steps`` actions: every act is timed at the client (request to
answer). The same steps run in process on an :class:`AdaptationSession` with the same agent and
seed (so the same decisions): its ``act`` is timed the same way. Reported: p50 and p95 of
both, and the service's overhead at p95 (HTTP p95 - in-process p95).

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
from clusterte.model_store import ModelStore
from clusterte.priors import ClusterModel
from clusterte.seeding import episode_rng
from flows.field import field_settings

TARGETS = np.array([[0.8, 0.6], [-0.7, 0.8], [-0.6, -0.9], [0.9, -0.5]])


def walk(session, steps: int) -> list[float]:
    """Act / observe ``steps`` times; seconds of each act."""
    pose, times = np.zeros(3), []
    for k in range(steps):
        target = TARGETS[(k // 8) % len(TARGETS)]
        t0 = time.perf_counter()
        d = session.act(pose, target)
        times.append(time.perf_counter() - t0)
        c, s = np.cos(pose[2]), np.sin(pose[2])
        m = d.mean
        end = pose + np.array([c * m[0] - s * m[1], s * m[0] + c * m[1], m[2]])
        end[:2] = np.clip(end[:2], -1.2, 1.2)
        session.observe(d.policy_id, m, pose, 3.0 * (k + 1), end)
        pose = end
    return times


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="configs/quick.yaml")
    ap.add_argument("--steps", type=int, default=64)
    ap.add_argument("--methods", nargs="+", default=["rte", "proposed"])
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
        with FieldClient(url, retries=1, timeout=30) as client:
            for _ in range(240):
                try:
                    client.health()
                    break
                except Exception:
                    time.sleep(0.25)
            for method in args.methods:
                remote = client.open("bench", method, settings.repertoire_id, seed=7)
                http = walk(remote, args.steps)
                local = AdaptationSession(
                    ctx.make_agent(method, model if method.startswith("proposed") else None),
                    ctx.params,
                    settings.arena,
                    settings.mcts,
                    episode_rng(7, 0),
                )
                here = walk(local, args.steps)
                row = {"method": method, "steps": args.steps}
                for name, t in (("http", http), ("in_process", here)):
                    ms = 1e3 * np.asarray(t)
                    row[f"{name}_p50_ms"] = float(np.percentile(ms, 50))
                    row[f"{name}_p95_ms"] = float(np.percentile(ms, 95))
                row["overhead_p95_ms"] = row["http_p95_ms"] - row["in_process_p95_ms"]
                row["ratio_p50"] = row["http_p50_ms"] / row["in_process_p50_ms"]
                rows.append(row)
    finally:
        proc.terminate()
        proc.wait(timeout=30)
    print(f"K = {ctx.K} policies, MCTS {settings.mcts}, model v{version}")
    print(f"{'method':>10} {'http p50':>9} {'p95':>7} {'local p50':>10} {'p95':>7} {'+p95 ms':>8}")
    for r in rows:
        print(
            f"{r['method']:>10} {r['http_p50_ms']:9.1f} {r['http_p95_ms']:7.1f} "
            f"{r['in_process_p50_ms']:10.1f} {r['in_process_p95_ms']:7.1f} "
            f"{r['overhead_p95_ms']:8.1f}"
        )
    write_json_atomic(
        args.out,
        {
            "benchmark": "field",
            "config": args.config,
            "n_policies": ctx.K,
            "model_version": version,
            "rows": rows,
            "machine": machine_info(),
        },
    )
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
