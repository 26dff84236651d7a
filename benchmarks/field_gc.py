"""Garbage-collector pauses in a field worker (issue #32): full collections with and without the
objects the process built before it serves frozen (:func:`flows.field_process.freeze_startup_objects`).

Needs a config whose pipeline ran. In one process, ``--sessions`` sessions of ``--method`` are
served round robin in process (act, then observe by the predicted move) for ``--acts`` actions
each, as a worker serves its robots: first as the process stands after its imports (the
reference; this process imports the pipeline's flows, as ``clusterte serve`` without
``--workers`` does, a worker fewer modules), then, after the freeze, with as many new sessions. A callback times every
collection; reported per pass: full (generation 2) collections, their longest pause, act
latency p50 / p95 / max, and the reference's longest pause over the frozen pass's (a ratio in
the same run).

    python benchmarks/field_gc.py --config configs/quick.yaml
"""

from __future__ import annotations

import argparse
import gc
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
import flows  # noqa: E402,F401, I001  (portable numerics before numpy's first use)
import numpy as np  # noqa: E402
from benchmarks._results import jsonable, machine_info, write_json_atomic  # noqa: E402
from clusterte.field import FieldSessions  # noqa: E402
from clusterte.methods import HEADLINE  # noqa: E402
from flows.field import field_settings  # noqa: E402
from flows.field_process import freeze_startup_objects  # noqa: E402

TARGET = [0.8, 0.6]


class Pauses:
    """Seconds of every collection, by generation, while :meth:`watch` is on."""

    def __init__(self) -> None:
        self.seconds: dict[int, list[float]] = {0: [], 1: [], 2: []}
        self._t0 = 0.0

    def __call__(self, phase: str, info: dict) -> None:
        if phase == "start":
            self._t0 = time.perf_counter()
        else:
            self.seconds[info["generation"]].append(time.perf_counter() - self._t0)


def serve_round_robin(sessions: FieldSessions, method: str, n: int, acts: int, first: int):
    """``n`` sessions served in turn for ``acts`` actions each; each act's seconds."""
    rep = sessions.settings.repertoire_id
    ids = [
        sessions.open(f"gc-{first + i}", method, rep, seed=first + i)["session_id"]
        for i in range(n)
    ]
    poses = {sid: np.zeros(3) for sid in ids}
    latency = []
    for k in range(acts):
        for sid in ids:
            pose = poses[sid]
            t0 = time.perf_counter()
            d = sessions.act(sid, pose.tolist(), TARGET)
            latency.append(time.perf_counter() - t0)
            m = np.asarray(d["prediction"]["mean"])
            c, s = np.cos(pose[2]), np.sin(pose[2])
            end = pose + np.array([c * m[0] - s * m[1], s * m[0] + c * m[1], m[2]])
            sessions.observe(sid, d["policy_id"], m.tolist(), pose.tolist(), 3.0 * (k + 1),
                             end.tolist())  # fmt: skip
            poses[sid] = end
    return latency


def run_pass(sessions: FieldSessions, args, first: int) -> dict:
    pauses = Pauses()
    gc.callbacks.append(pauses)
    try:
        latency = serve_round_robin(sessions, args.method, args.sessions, args.acts, first)
    finally:
        gc.callbacks.remove(pauses)
    ms = 1e3 * np.asarray(latency)
    full = 1e3 * np.asarray(pauses.seconds[2])
    return {
        "tracked_objects": len(gc.get_objects()),
        "frozen_objects": gc.get_freeze_count(),
        "full_collections": len(full),
        "full_pause_max_ms": float(full.max()) if len(full) else 0.0,
        "full_pause_total_ms": float(full.sum()),
        "young_pause_total_ms": 1e3 * sum(pauses.seconds[0] + pauses.seconds[1]),
        "act_p50_ms": float(np.percentile(ms, 50)),
        "act_p95_ms": float(np.percentile(ms, 95)),
        "act_max_ms": float(ms.max()),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="configs/quick.yaml")
    ap.add_argument("--method", default=HEADLINE)
    ap.add_argument("--sessions", type=int, default=32, help="sessions served round robin")
    ap.add_argument("--acts", type=int, default=12, help="actions per session")
    ap.add_argument("--out", default="benchmarks/results/field_gc.json")
    args = ap.parse_args()
    machine = machine_info()
    with tempfile.TemporaryDirectory(prefix="field-gc-") as tmp:
        sessions = FieldSessions(field_settings(args.config, state_dir=str(Path(tmp) / "state")))
        rows = {"reference": run_pass(sessions, args, 0)}
        freeze_startup_objects()
        try:
            rows["frozen"] = run_pass(sessions, args, args.sessions)
        finally:
            gc.unfreeze()
    ref, frozen = rows["reference"], rows["frozen"]
    ratio = ref["full_pause_max_ms"] / max(frozen["full_pause_max_ms"], 1e-9)
    print("| pass | tracked objects | full collections | longest ms | act p50 / p95 / max ms |")
    print("|---|---:|---:|---:|---:|")
    for name, r in rows.items():
        print(
            f"| {name} | {r['tracked_objects']:,} | {r['full_collections']} | "
            f"{r['full_pause_max_ms']:.1f} | {r['act_p50_ms']:.1f} / {r['act_p95_ms']:.1f} / "
            f"{r['act_max_ms']:.1f} |"
        )
    print(f"longest full collection, reference / frozen: {ratio:.1f}x")
    result = {
        "benchmark": "field_gc",
        "settings": {k: v for k, v in vars(args).items() if k != "out"},
        "machine": machine,
        "rows": rows,
        "longest_full_collection_ratio": ratio,
    }
    write_json_atomic(args.out, jsonable(result))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
