"""Portable numerics (issue #29): what differs between dispatch modes, and what pinning costs.

Each mode runs in its own process (numpy reads its dispatch settings once, at import):

* ``native``        -- numpy and OpenBLAS pick their kernels for this CPU (AVX-512 here, if any);
* ``avx2-machine``  -- native, with the dispatch and BLAS an AVX2 CPU without AVX-512 picks by
                       default (numpy capped at X86_V3, OpenBLAS Haswell, 2 BLAS threads);
* ``portable``      -- the pipeline's default (``clusterte.numerics``);
* ``x86-64-v2``     -- numpy capped at its baseline (no AVX2): a CPU the portable mode refuses.

Per mode: a digest of each numpy ufunc's output on fixed data, of hexapod rollouts, of a GP
posterior and of MCTS decisions (same digest = same bits), and the seconds of a fixed workload
(rollouts, GP observe/predict, planning: the pipeline's own hot paths). Ratio = seconds /
native seconds, in the same run.

Usage: python benchmarks/numerics.py [--rollouts 24] [--out benchmarks/results/numerics.json]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from clusterte import numerics  # noqa: E402  (imports no numpy: the children pin their own)

V3_CAP = numerics.PORTABLE_ENVIRONMENT["NPY_DISABLE_CPU_FEATURES"]
MODES = {
    "native": {"CLUSTERTE_NUMERICS": "native"},
    "avx2-machine": {
        "CLUSTERTE_NUMERICS": "native",
        "NPY_DISABLE_CPU_FEATURES": V3_CAP,
        "OPENBLAS_CORETYPE": "Haswell",
        "OPENBLAS_NUM_THREADS": "2",
    },
    "portable": {"CLUSTERTE_NUMERICS": "portable"},
    "x86-64-v2": {
        "CLUSTERTE_NUMERICS": "native",
        "NPY_DISABLE_CPU_FEATURES": "X86_V3 " + V3_CAP,
        "OPENBLAS_CORETYPE": "Haswell",
        "OPENBLAS_NUM_THREADS": "1",
    },
}
PINNED = (*numerics.PORTABLE_ENVIRONMENT, numerics.MODE_VARIABLE)


def _digest(*arrays) -> str:
    import hashlib

    import numpy as np

    h = hashlib.sha256()
    for a in arrays:
        h.update(np.ascontiguousarray(np.asarray(a, dtype=float)).tobytes())
    return h.hexdigest()[:10]


def measure(n_rollouts: int) -> dict:
    """The child process: digests and seconds under whatever mode its environment sets."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    # isort: off
    import flows  # noqa: F401  (applies the numeric mode before numpy loads)
    import time

    import numpy as np
    from adapt import synthetic_repertoire
    from clusterte import numerics
    from clusterte.adapt.mcts import Arena, MCTSConfig, plan
    from clusterte.gp import GaussianProcess, Kernel
    from clusterte.sim.conditions import ConditionSpec
    from clusterte.sim.world import HexapodWorld, SimSettings

    # isort: on

    rng = np.random.default_rng(0)
    x = rng.normal(size=20001) * 3
    ufuncs = {
        "exp": np.exp(x),
        "log": np.log(np.abs(x)),
        "sin": np.sin(x),
        "cos": np.cos(x),
        "tanh": np.tanh(x),
        "arctan": np.arctan(x),
        "arctan2": np.arctan2(x, x[::-1]),
        "power": np.power(np.abs(x), 1.7),
        "expm1": np.expm1(x),
        "log1p": np.log1p(np.abs(x)),
        "sqrt": np.sqrt(np.abs(x)),
        "sum": [x.sum(), x[::3].sum()],
        "matmul": x[:200] @ x[:200],
    }
    out = {"digests": {f"numpy.{k}": _digest(v) for k, v in ufuncs.items()}}

    settings = SimSettings(timestep=1 / 120, solver_iterations=50)
    world = HexapodWorld(ConditionSpec(), settings)
    params = np.random.default_rng(1).random((n_rollouts, 36))
    t0 = time.perf_counter()
    rolls = [world.rollout_from_reset(p) for p in params]
    t_roll = time.perf_counter() - t0
    world.close()
    out["digests"]["rollouts"] = _digest([[r.dx, r.dy, r.dyaw] for r in rolls])

    K = 400
    X = np.random.default_rng(2).random((K, 8))
    kernel = Kernel("matern52", np.full(8, 0.4), 0.02, 1e-4)
    t0 = time.perf_counter()
    means = []
    for rep in range(5):
        gp = GaussianProcess(kernel, X, np.zeros(K))
        for i in range(30):
            gp.observe((7 * i + rep) % K, float(np.sin(i + rep)))
            m, v = gp.predict()
        means.append(np.concatenate([m, v]))
    t_gp = time.perf_counter() - t0
    out["digests"]["gp_posterior"] = _digest(means)

    cfg = MCTSConfig(iterations=200, max_depth=5)
    arena = Arena(-1.5, 1.5, -1.5, 1.5)
    t0 = time.perf_counter()
    actions = []
    for sd in range(6):
        prng = np.random.default_rng(sd)
        mean, var = synthetic_repertoire(213, prng)
        actions.append(plan((0.0, 0.0, 0.0), (1.0, 0.5), mean, var, arena, cfg, prng))
    t_plan = time.perf_counter() - t0
    out["digests"]["mcts_actions"] = _digest(actions)
    out["seconds"] = {
        "rollouts": t_roll,
        "gp": t_gp,
        "mcts": t_plan,
        "total": t_roll + t_gp + t_plan,
    }
    m = numerics.machine()
    out["dispatch"] = m["numpy_dispatch_active"]
    out["blas"] = sorted({f"{b['architecture']} x{b['num_threads']}" for b in m["blas"]})
    return out


def run_mode(name: str, n_rollouts: int) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in PINNED}
    env.update(MODES[name])
    proc = subprocess.run(
        [sys.executable, __file__, "--child", "--rollouts", str(n_rollouts)],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        check=False,
    )
    if proc.returncode != 0:
        raise SystemExit(f"mode {name} failed:\n{proc.stderr[-2000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rollouts", type=int, default=24, help="hexapod rollouts per mode")
    ap.add_argument("--repeats", type=int, default=2, help="rounds over the modes (best time)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks/results/numerics.json"))
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(measure(args.rollouts)))
        return
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from _results import machine_info, write_json_atomic

    results: dict[str, dict] = {}
    for r in range(args.repeats):  # interleaved, so load drifts hit every mode alike
        for name in MODES:
            print(f"round {r + 1}/{args.repeats}: {name} ...", file=sys.stderr)
            res = run_mode(name, args.rollouts)
            best = results.get(name)
            if best is None or res["seconds"]["total"] < best["seconds"]["total"]:
                results[name] = res
    ref = results["portable"]["digests"]
    native_s = results["native"]["seconds"]
    keys = list(ref)
    print(f"{'mode':14s} {'dispatch':22s} {'BLAS':14s} " + " ".join(f"{k[:9]:>9s}" for k in keys))
    for name, res in results.items():
        same = ["=" if res["digests"][k] == ref[k] else "DIFF" for k in keys]
        print(
            f"{name:14s} {'+'.join(res['dispatch']):22s} {','.join(res['blas']):14s} "
            + " ".join(f"{s:>9s}" for s in same)
        )
    print("\n(= : same bits as the portable mode)\n")
    print(
        f"{'mode':14s} {'rollouts s':>11s} {'gp s':>8s} {'mcts s':>8s} {'total s':>8s} "
        f"{'/ native':>9s}"
    )
    for name, res in results.items():
        s = res["seconds"]
        res["ratio_to_native"] = {k: s[k] / native_s[k] for k in s}
        print(
            f"{name:14s} {s['rollouts']:11.2f} {s['gp']:8.2f} {s['mcts']:8.2f} "
            f"{s['total']:8.2f} {res['ratio_to_native']['total']:9.3f}"
        )
    write_json_atomic(
        args.out,
        {
            "machine": machine_info(),
            "rollouts": args.rollouts,
            "repeats": args.repeats,
            "modes": {k: MODES[k] for k in results},
            "results": results,
        },
    )
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
