"""Seconds per Gibbs sweep of the DP clustering vs the number of experiences.

Synthetic experiences from the seed's linear model (eq. 15; ``clusterte.dp.synthetic_problem``)
with 4 hidden situations, ``--obs`` observations each. For each size the sampler runs
``--sweeps`` sweeps; a run's time is the median over the sweeps after the first (the first
sweep's kernel MLE starts from the default kernels and is not representative), and the
fastest of ``--repeats`` runs is reported (robust to a loaded machine).

    python benchmarks/dp.py --sizes 500 1000 2000 --out benchmarks/results/dp.json

With ``--subclusters`` every situation holds ``--environments`` environments (seed §5) and the
second DP (``clusterte.dp.fit_subclusters``, ``--sweeps`` sweeps after its sequential
placement) runs on the first DP's model; a sweep then costs a first-level sweep plus a
sub-cluster sweep (summed over clusters, median over the sweeps after the placement):

    python benchmarks/dp.py --subclusters --sizes 1000 2000 --out benchmarks/results/dp_subclusters.json

Target: time per sweep grows linearly, i.e. the 1000 -> 2000 ratio is at most ~2.3.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time
from pathlib import Path

import numpy as np
from _results import write_json_atomic  # noqa: E402
from sklearn.metrics import adjusted_rand_score

from clusterte.dp import (
    DPConfig,
    SubclusterConfig,
    fit_subclusters,
    gibbs_cluster,
    synthetic_problem,
)


def bench_one(n: int, args: argparse.Namespace) -> dict:
    n_clusters = args.clusters
    per = [n // n_clusters + (1 if i < n % n_clusters else 0) for i in range(n_clusters)]
    prob = synthetic_problem(
        n_policies=args.policies,
        n_sim=args.sim,
        n_clusters=n_clusters,
        per_cluster=per,
        n_obs=(args.obs, args.obs),
        seed=args.seed,
        sub_per_cluster=args.environments if args.subclusters else 1,
    )
    cap = args.mle_max_experiences
    cfg = DPConfig(
        sweeps=args.sweeps, burn_in=1, seed=args.seed, mle_max_experiences=cap if cap else None
    )
    t0 = time.perf_counter()
    model, trace = gibbs_cluster(
        prob.experiences, prob.features, prob.intact, prob.vectors, prob.sim_outcomes, cfg
    )
    total = time.perf_counter() - t0
    later = trace[1:] if len(trace) > 1 else trace
    extra = {}
    if args.subclusters:
        records: list[dict] = []
        t1 = time.perf_counter()
        subs = fit_subclusters(
            model,
            prob.experiences,
            prob.features,
            prob.intact,
            prob.vectors,
            SubclusterConfig(sweeps=args.sweeps, seed=args.seed),
            trace=records,
        )
        per_sweep: dict[int, float] = {}
        for rec in records:
            per_sweep[rec["sweep"]] = per_sweep.get(rec["sweep"], 0.0) + rec["seconds"]
        where = {m: j for j, sub in enumerate(subs) for m in sub.members}
        environment = prob.labels * 1000 + prob.sub_labels
        sub_sweep = statistics.median(v for k, v in per_sweep.items() if k > 0)
        extra = {
            "seconds_subcluster_sweep": sub_sweep,
            "seconds_subcluster_placement": per_sweep.get(0, 0.0),
            "seconds_subclusters_total": time.perf_counter() - t1,
            "n_subclusters": len(subs),
            "subcluster_ari": float(
                adjusted_rand_score(environment, [where[e.id] for e in prob.experiences])
            ),
        }
    first = statistics.median(r["seconds"] for r in later)
    return {
        "experiences": n,
        "observations_per_experience": args.obs,
        "sweeps": args.sweeps,
        "seconds_per_sweep": first + extra.get("seconds_subcluster_sweep", 0.0),
        "seconds_first_level_sweep": first,
        "seconds_moves_per_sweep": statistics.median(r["seconds_moves"] for r in later),
        "seconds_kernel_mle_per_sweep": statistics.median(r["seconds_kernels"] for r in later),
        "seconds_first_sweep": trace[0]["seconds"],
        "seconds_total": total,
        "sweep_seconds": [r["seconds"] for r in trace],
        "n_clusters": model.n_clusters,
        "ari": float(adjusted_rand_score(prob.labels, model.assignment())),
        **extra,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[500, 1000, 2000])
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/dp.json"))
    ap.add_argument("--sweeps", type=int, default=5)
    ap.add_argument("--obs", type=int, default=20, help="observations per experience")
    ap.add_argument("--policies", type=int, default=1000, help="repertoire size K")
    ap.add_argument("--sim", type=int, default=16, help="simulated conditions M")
    ap.add_argument("--clusters", type=int, default=4, help="hidden situations")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--mle-max-experiences",
        type=int,
        default=DPConfig().mle_max_experiences or 0,
        help="cap on experiences per kernel MLE (0 = no cap); default: DPConfig's",
    )
    ap.add_argument(
        "--repeats", type=int, default=2, help="runs per size; the fastest run is reported"
    )
    ap.add_argument("--subclusters", action="store_true", help="also run the second DP (seed §5)")
    ap.add_argument(
        "--environments", type=int, default=2, help="environments per situation (--subclusters)"
    )
    args = ap.parse_args(argv)

    rows = []
    for n in args.sizes:
        runs = [bench_one(n, args) for _ in range(max(1, args.repeats))]
        row = min(runs, key=lambda r: r["seconds_per_sweep"])
        row["seconds_per_sweep_all_repeats"] = [r["seconds_per_sweep"] for r in runs]
        rows.append(row)
        sub = (
            f"; sub-clusters {row['seconds_subcluster_sweep']:.3f} s/sweep, "
            f"{row['n_subclusters']} sub-clusters, ARI {row['subcluster_ari']:.3f}"
            if args.subclusters
            else ""
        )
        print(
            f"  {n:6d} experiences: {row['seconds_per_sweep']:.3f} s/sweep "
            f"(kernel MLE {row['seconds_kernel_mle_per_sweep']:.3f} s), "
            f"{row['n_clusters']} clusters, ARI {row['ari']:.3f}{sub}",
            flush=True,
        )
    by_n = {r["experiences"]: r["seconds_per_sweep"] for r in rows}
    ratios = {}
    for a, b in zip(args.sizes, args.sizes[1:], strict=False):
        ratios[f"{a}->{b}"] = by_n[b] / by_n[a] if by_n[a] > 0 else float("nan")
    growth = ratios.get("1000->2000")

    print()
    print(
        f"{'experiences':>11} {'s/sweep':>9} {'MLE s':>8} {'ratio':>7} {'clusters':>8} {'ARI':>6}"
    )
    prev = None
    for r in rows:
        ratio = "" if prev is None else f"{r['seconds_per_sweep'] / prev:.2f}x"
        print(
            f"{r['experiences']:>11d} {r['seconds_per_sweep']:>9.3f} "
            f"{r['seconds_kernel_mle_per_sweep']:>8.3f} {ratio:>7} {r['n_clusters']:>8d} "
            f"{r['ari']:>6.3f}"
        )
        prev = r["seconds_per_sweep"]
    if growth is not None:
        verdict = "OK" if growth <= 2.3 else "ABOVE TARGET"
        print(f"growth 1000 -> 2000: {growth:.2f}x (target <= 2.3x): {verdict}")

    result = {
        "benchmark": "dp_gibbs_seconds_per_sweep"
        + ("_with_subclusters" if args.subclusters else ""),
        "settings": vars(args) | {"out": str(args.out)},
        "machine": {"python": platform.python_version(), "cpus": os.cpu_count()},
        "numpy": np.__version__,
        "results": rows,
        "growth_ratios": ratios,
        "growth_1000_2000": growth,
        "target_growth_1000_2000": 2.3,
    }
    write_json_atomic(args.out, result)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
