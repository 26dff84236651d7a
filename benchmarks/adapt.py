"""Benchmark the adaptation-time numerics of clusterte.gp (and, if present, the planner).

(a) Incremental GP observe + predict over K policies for n = 1..N observations versus
    scikit-learn's GaussianProcessRegressor(optimizer=None) refit + predict(return_std=True)
    at every step.
(b) Block-diagonal log marginal likelihood (+ gradient) on B blocks of 20 points, batched
    versus a per-block scipy loop, and a full fit_kernel.
(c) One planner decision (clusterte.adapt.mcts.plan) at K = 2000 on synthetic
    repertoires, in three situations.

Usage: python benchmarks/adapt.py [--quick] [--out benchmarks/results/adapt.json]
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import sys
import time
from functools import partial
from pathlib import Path

import numpy as np
import scipy
import sklearn
from scipy.linalg import cho_factor, cho_solve
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF, ConstantKernel, Matern, WhiteKernel

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _results import write_json_atomic  # noqa: E402

from clusterte.adapt.mcts import Arena, DistanceField, MCTSConfig, distance_field, plan  # noqa: E402
from clusterte.gp import (  # noqa: E402
    GaussianProcess,
    Kernel,
    fit_kernel,
    kernel_matrix,
    log_marginal_likelihood,
    pack_blocks,
)


def sk_kernel(k: Kernel):
    base = (
        Matern(length_scale=k.lengthscales, nu=2.5)
        if k.kind == "matern52"
        else RBF(length_scale=k.lengthscales)
    )
    return ConstantKernel(k.signal_var) * base + WhiteKernel(k.noise_var)


# --------------------------------------------------------------------------- (a)


def run_ours(kernel, X_all, prior, idx, y) -> tuple[np.ndarray, np.ndarray]:
    """Per-step times (n_steps,) of observe + predict, and the final posterior mean."""
    gp = GaussianProcess(kernel, X_all, prior)
    times = np.empty(len(idx))
    for t, (i, yi) in enumerate(zip(idx, y, strict=True)):
        t0 = time.perf_counter()
        gp.observe(i, yi)
        mean, var = gp.predict()
        times[t] = time.perf_counter() - t0
    return times, mean


def run_sklearn(kernel, X_all, prior, idx, y) -> tuple[np.ndarray, np.ndarray]:
    times = np.empty(len(idx))
    for t in range(len(idx)):
        t0 = time.perf_counter()
        gpr = GaussianProcessRegressor(kernel=sk_kernel(kernel), optimizer=None, alpha=0.0)
        gpr.fit(X_all[idx[: t + 1]], y[: t + 1] - prior[idx[: t + 1]])
        m, s = gpr.predict(X_all, return_std=True)
        mean = m + prior
        times[t] = time.perf_counter() - t0
    return times, mean


def bench_gp(K: int, n_steps: int, repeats: int, sk_repeats: int, rng) -> dict:
    q = 2
    kernel = Kernel("matern52", [0.2, 0.2], 0.05, 1e-4)
    X_all = rng.uniform(size=(K, q))
    prior = 0.1 * np.sin(4 * X_all[:, 0]) * np.cos(3 * X_all[:, 1])
    idx = rng.integers(0, K, size=n_steps)
    idx[n_steps // 2] = idx[0]  # a repeated policy, as in real adaptation
    y = prior[idx] + 0.05 + 0.01 * rng.normal(size=n_steps)

    ours = np.array([run_ours(kernel, X_all, prior, idx, y)[0] for _ in range(repeats)])
    theirs = np.array([run_sklearn(kernel, X_all, prior, idx, y)[0] for _ in range(sk_repeats)])
    m_ours = run_ours(kernel, X_all, prior, idx, y)[1]
    m_sk = run_sklearn(kernel, X_all, prior, idx, y)[1]

    ours_step, sk_step = np.median(ours, 0), np.median(theirs, 0)
    total_ours, total_sk = float(np.median(ours.sum(1))), float(np.median(theirs.sum(1)))
    per_step = {}
    for n in (10, 25, 50):
        if n <= n_steps:
            a, b = float(ours_step[n - 1]), float(sk_step[n - 1])
            per_step[str(n)] = {"ours_s": a, "sklearn_s": b, "speedup": b / a}
    return {
        "K": K,
        "q": q,
        "n_steps": n_steps,
        "kernel": repr(kernel),
        "repeats": {"ours": repeats, "sklearn": sk_repeats},
        "loop_ours_s": total_ours,
        "loop_sklearn_s": total_sk,
        "loop_speedup": total_sk / total_ours,
        "per_step": per_step,
        "max_abs_mean_diff_vs_sklearn": float(np.max(np.abs(m_ours - m_sk))),
    }


# --------------------------------------------------------------------------- (b)


def lml_loop(theta, kind, X_blocks, r_blocks):
    """Reference: one scipy Cholesky per block, same value and gradient."""
    k = Kernel.from_theta(kind, theta)
    q = k.q
    value, grad = 0.0, np.zeros(q + 2)
    for X, r in zip(X_blocks, r_blocks, strict=True):
        D = (X[:, None, :] - X[None, :, :]) ** 2 / k.lengthscales**2  # (n,n,q)
        R2 = D.sum(-1)
        if kind == "se":
            Kf = k.signal_var * np.exp(-0.5 * R2)
            G = Kf
        else:
            rr = np.sqrt(5.0 * R2)
            e = k.signal_var * np.exp(-rr)
            Kf = (1 + rr + rr**2 / 3) * e
            G = 5.0 / 3.0 * (1 + rr) * e
        c = cho_factor(Kf + k.noise_var * np.eye(len(r)), lower=True)
        alpha = cho_solve(c, r)
        value += -0.5 * r @ alpha - np.log(np.diag(c[0])).sum() - 0.5 * len(r) * np.log(2 * np.pi)
        W = np.outer(alpha, alpha) - cho_solve(c, np.eye(len(r)))
        grad[:q] += 0.5 * np.einsum("ij,ijk->k", W * G, D)
        grad[q] += 0.5 * np.sum(W * Kf)
        grad[q + 1] += 0.5 * k.noise_var * np.trace(W)
    return value, grad


def timeit_min(fn, number: int, repeat: int = 5) -> float:
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(number):
            fn()
        best = min(best, (time.perf_counter() - t0) / number)
    return best


def bench_lml(n_blocks: int, block_size: int, number: int, rng) -> dict:
    out = {"n_blocks": n_blocks, "block_size": block_size}
    for kind in ("matern52", "se"):
        true = Kernel(kind, [0.2, 0.5], 1.5, 0.05)
        X_blocks, r_blocks = [], []
        for _ in range(n_blocks):
            X = rng.uniform(size=(block_size, 2))
            C = kernel_matrix(true, X, X) + true.noise_var * np.eye(block_size)
            X_blocks.append(X)
            r_blocks.append(np.linalg.cholesky(C) @ rng.normal(size=block_size))
        theta = np.log([0.3, 0.3, 1.0, 0.1])
        v_b, g_b = log_marginal_likelihood(theta, kind, X_blocks, r_blocks)
        v_l, g_l = lml_loop(theta, kind, X_blocks, r_blocks)
        assert np.isclose(v_b, v_l, rtol=1e-9) and np.allclose(g_b, g_l, rtol=1e-7), kind
        args = (theta, kind, X_blocks, r_blocks)
        t_batched = timeit_min(partial(log_marginal_likelihood, *args), number)
        t_value = timeit_min(partial(log_marginal_likelihood, *args, eval_gradient=False), number)
        blocks = pack_blocks(X_blocks, r_blocks)
        t_packed = timeit_min(partial(log_marginal_likelihood, theta, kind, blocks), number)
        t_pack = timeit_min(partial(pack_blocks, X_blocks, r_blocks), number)
        t_loop = timeit_min(partial(lml_loop, *args), max(1, number // 4))
        t0 = time.perf_counter()
        fit = fit_kernel(kind, X_blocks, r_blocks, n_restarts=2, rng=0)
        t_fit = time.perf_counter() - t0
        out[kind] = {
            "lml_grad_batched_s": t_batched,
            "lml_value_only_s": t_value,
            "lml_grad_prepacked_s": t_packed,
            "pack_blocks_s": t_pack,
            "lml_grad_loop_s": t_loop,
            "batched_speedup_vs_loop": t_loop / t_batched,
            "fit_kernel_s": t_fit,
            "fit_kernel_restarts": 2,
            "true_kernel": repr(true),
            "fitted_kernel": repr(fit),
        }
    return out


# --------------------------------------------------------------------------- (c)


def synthetic_repertoire(K: int, rng: np.random.Generator, radius: float = 0.5):
    """Synthetic (mean, var), each (K, 3): end points uniform over a disc of ``radius``, yaw
    in ±0.6 rad, per-dim std between 1 and 8 cm (yaw 0.02–0.15 rad)."""
    r = radius * np.sqrt(rng.random(K))
    th = rng.uniform(-math.pi, math.pi, K)
    mean = np.stack([r * np.cos(th), r * np.sin(th), rng.uniform(-0.6, 0.6, K)], axis=1)
    std = np.stack(
        [rng.uniform(0.01, 0.08, K), rng.uniform(0.01, 0.08, K), rng.uniform(0.02, 0.15, K)],
        axis=1,
    )
    return mean, std**2


def benchmark_decision(K: int = 2000, seeds: int = 5, cfg: MCTSConfig | None = None) -> dict:
    """Time single decisions at ``cfg`` (default config) on synthetic repertoires (outcomes
    spread over a disc of radius 0.5 m, see :func:`synthetic_repertoire`).

    Per seed, three situations in a 4 m x 4 m arena: a target ~1.9 m away behind two
    obstacles, the same in an empty arena, and a target 0.45 m ahead with the robot 0.25 m
    from a wall.  Decision times exclude the one-off :class:`DistanceField` build per
    (arena, target), reported separately as ``field_build_ms``."""
    # the committed decision times were measured at 400 descents, depth 10, discount 0.95
    cfg = MCTSConfig(iterations=400, max_depth=10, gamma=0.95) if cfg is None else cfg
    boxes = ((0.0, 0.6, 0.3, 0.3), (-0.8, -0.6, 0.25, 0.4))
    scenarios = [
        (Arena(-2.0, 2.0, -2.0, 2.0, obstacles=boxes), (-1.2, 0.0, 0.3), (0.6, 1.2)),
        (Arena(-2.0, 2.0, -2.0, 2.0), (-1.2, 0.0, 0.3), (0.6, 1.2)),
        (Arena(-2.0, 2.0, -2.0, 2.0, obstacles=boxes), (1.0, 1.75, 0.0), (1.45, 1.7)),
    ]
    builds = []
    for arena, _, target in scenarios:
        if arena.obstacles:  # the build distance_field caches (same rounded target)
            t0 = time.perf_counter()
            DistanceField(arena, (round(float(target[0]), 9), round(float(target[1]), 9)))
            builds.append(time.perf_counter() - t0)
    for arena, _, target in scenarios:
        distance_field(arena, target)  # fill the cache: decisions exclude the build
    field_ms = 1e3 * float(np.mean(builds)) if builds else 0.0
    # warm-up (caches, first-call overheads)
    wm, wv = synthetic_repertoire(K, np.random.default_rng(12345))
    for arena, pose, target in scenarios:
        plan(pose, target, wm, wv, arena, cfg, np.random.default_rng(0))
    times, actions = [], []
    for sd in range(seeds):
        rng = np.random.default_rng(sd)
        mean, var = synthetic_repertoire(K, rng)
        for arena, pose, target in scenarios:
            t1 = time.perf_counter()
            a = plan(pose, target, mean, var, arena, cfg, rng)
            times.append(time.perf_counter() - t1)
            actions.append(a)
    ms = 1e3 * np.asarray(times)
    return {
        "K": K,
        "seeds": seeds,
        "decisions": len(times),
        "iterations": cfg.iterations,
        "max_depth": cfg.max_depth,
        "n_candidates": cfg.n_candidates,
        "ms_per_decision_median": float(np.median(ms)),
        "ms_per_decision_mean": float(ms.mean()),
        "ms_per_decision_p90": float(np.percentile(ms, 90)),
        "ms_per_decision_max": float(ms.max()),
        "us_per_iteration_median": float(1e3 * np.median(ms) / cfg.iterations),
        "field_build_ms": float(field_ms),
        "actions": actions,
    }


# --------------------------------------------------------------------------- main


def print_report(res: dict) -> None:
    g = res["gp"]
    print(f"\n(a) GP observe+predict, K={g['K']}, q={g['q']}, n=1..{g['n_steps']}")
    print(f"{'':24s}{'ours':>12s}{'sklearn':>12s}{'speedup':>10s}")
    print(
        f"{'whole loop':24s}{g['loop_ours_s'] * 1e3:10.2f}ms{g['loop_sklearn_s'] * 1e3:10.2f}ms"
        f"{g['loop_speedup']:9.1f}x"
    )
    for n, s in g["per_step"].items():
        print(
            f"{'step n=' + n:24s}{s['ours_s'] * 1e3:10.3f}ms{s['sklearn_s'] * 1e3:10.3f}ms"
            f"{s['speedup']:9.1f}x"
        )
    print(f"max |mean - sklearn mean| = {g['max_abs_mean_diff_vs_sklearn']:.2e}")
    b = res["lml"]
    print(f"\n(b) log marginal likelihood, {b['n_blocks']} blocks x {b['block_size']} points")
    print(
        f"{'kernel':10s}{'grad batched':>14s}{'prepacked':>12s}{'value only':>12s}"
        f"{'grad loop':>12s}{'speedup':>9s}{'fit_kernel':>12s}"
    )
    for kind in ("matern52", "se"):
        s = b[kind]
        print(
            f"{kind:10s}{s['lml_grad_batched_s'] * 1e3:12.3f}ms"
            f"{s['lml_grad_prepacked_s'] * 1e3:10.3f}ms{s['lml_value_only_s'] * 1e3:10.3f}ms"
            f"{s['lml_grad_loop_s'] * 1e3:10.3f}ms{s['batched_speedup_vs_loop']:8.1f}x"
            f"{s['fit_kernel_s']:11.3f}s"
        )
        print(f"{'':10s}true {s['true_kernel']}\n{'':10s}fit  {s['fitted_kernel']}")
    print("\n(c) planner decision:", res["decision"] if res["decision"] else "not available")


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/adapt.json"))
    ap.add_argument("--quick", action="store_true", help="smaller sizes, fewer repeats")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    rng = np.random.default_rng(args.seed)
    if args.quick:
        gp_cfg = {"K": 500, "n_steps": 25, "repeats": 3, "sk_repeats": 1}
        lml_cfg = {"n_blocks": 30, "block_size": 20, "number": 5}
    else:
        gp_cfg = {"K": 2000, "n_steps": 50, "repeats": 11, "sk_repeats": 3}
        lml_cfg = {"n_blocks": 100, "block_size": 20, "number": 20}

    res = {
        "quick": args.quick,
        "env": {
            "python": platform.python_version(),
            "numpy": np.__version__,
            "scipy": scipy.__version__,
            "sklearn": sklearn.__version__,
            "cpu_count": os.cpu_count(),
            "loadavg_1min": os.getloadavg()[0],
            "blas_threads_env": {
                k: os.environ[k]
                for k in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")
                if k in os.environ
            },
        },
        "gp": bench_gp(**gp_cfg, rng=rng),
        "lml": bench_lml(**lml_cfg, rng=rng),
    }
    try:
        res["decision"] = benchmark_decision()
    except Exception as exc:  # the planner benchmark must never break the GP benchmark
        res["decision"] = {"error": f"{type(exc).__name__}: {exc}"}
    res["env"]["loadavg_1min_end"] = os.getloadavg()[0]
    print_report(res)
    write_json_atomic(args.out, res, default=float)
    print(f"\nwrote {args.out}")
    return res


if __name__ == "__main__":
    main()
