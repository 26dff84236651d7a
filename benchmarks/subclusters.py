"""What sub-clusters cost a robot: the proposed_sub agent against the proposed agent (seed §5).

A synthetic fleet at the study's scale (``clusterte.dp.synthetic_problem``: K policies, 7
situations x 2 environments, 96 experiences of 20 observations), clustered by the first DP and
sub-clustered by the second. Then both agents are built from the same model and run the same
``--steps`` observe + predict steps (what an episode does besides planning and simulating);
the fastest of ``--repeats`` runs is reported, and the ratio proposed_sub / proposed.

    python benchmarks/subclusters.py --out benchmarks/results/subclusters.json
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from _results import machine_info, write_json_atomic  # noqa: E402

from clusterte.adapt.agents import (
    MixtureAgent,
    proposed_components,
    subcluster_components,
)
from clusterte.dp import (
    DPConfig,
    SubclusterConfig,
    fit_subclusters,
    gibbs_cluster,
    synthetic_problem,
)

#: The two agents' labels in the table and the JSON.
CLUSTERS = "clusters"
SUBCLUSTERS = "clusters_x_subclusters"


def time_agent(make, steps: int, outcomes: np.ndarray, repeats: int) -> dict:
    best_build, best_steps = np.inf, np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        agent = make()
        t1 = time.perf_counter()
        for i in range(steps):
            agent.predict()
            agent.observe(i, outcomes[i])
        t2 = time.perf_counter()
        best_build, best_steps = min(best_build, t1 - t0), min(best_steps, t2 - t1)
    return {
        "seconds_build": best_build,
        "seconds_steps": best_steps,
        "components": len(agent.components),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policies", type=int, default=213, help="repertoire size K (quick, study)")
    ap.add_argument("--steps", type=int, default=32, help="observe + predict steps per episode")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/subclusters.json"))
    args = ap.parse_args(argv)

    prob = synthetic_problem(
        n_policies=args.policies,
        n_clusters=7,
        per_cluster=[14] * 6 + [12],
        n_obs=(20, 20),
        sub_per_cluster=2,
        sub_scale=0.02,
        env_scale=0.3,
        noise=0.01,
        seed=args.seed,
    )
    model, _ = gibbs_cluster(
        prob.experiences,
        prob.features,
        prob.intact,
        prob.vectors,
        prob.sim_outcomes,
        DPConfig(sweeps=5, burn_in=1, seed=args.seed),
    )
    t0 = time.perf_counter()
    subs = fit_subclusters(
        model, prob.experiences, prob.features, prob.intact, prob.vectors, SubclusterConfig()
    )
    seconds_subclusters = time.perf_counter() - t0
    means = model.prior_means(prob.intact, prob.vectors)
    kernels = [c.kernels for c in model.clusters]
    common = (means, kernels, model.weights)
    tail = (prob.intact, kernels[0], 0.05)
    outcomes = prob.sub_outcomes[0, 0, : args.steps] + 0.01

    # The component structures of the cluster mixture and of the sub-cluster mixture (the
    # methods proposed and proposed_sub), built by hand on the synthetic fleet.
    def clusters() -> MixtureAgent:
        return MixtureAgent(CLUSTERS, proposed_components(*common, *tail), prob.features)

    def subclusters() -> MixtureAgent:
        comps = subcluster_components(*common, subs, 1.0, *tail)
        return MixtureAgent(SUBCLUSTERS, comps, prob.features)

    rows = {
        name: time_agent(make, args.steps, outcomes, args.repeats)
        for name, make in ((CLUSTERS, clusters), (SUBCLUSTERS, subclusters))
    }
    ref = rows[CLUSTERS]
    print(f"{model.n_clusters} clusters, {len(subs)} sub-clusters ({seconds_subclusters:.2f} s)")
    print(f"{'agent':>22} {'components':>10} {'build ms':>9} {'steps ms':>9} {'ratio':>6}")
    for name, r in rows.items():
        r["ratio_total"] = (r["seconds_build"] + r["seconds_steps"]) / (
            ref["seconds_build"] + ref["seconds_steps"]
        )
        print(
            f"{name:>22} {r['components']:>10d} {1e3 * r['seconds_build']:>9.1f} "
            f"{1e3 * r['seconds_steps']:>9.1f} {r['ratio_total']:>5.2f}x"
        )
    write_json_atomic(
        args.out,
        {
            "benchmark": "subcluster_agent_cost",
            "settings": vars(args) | {"out": str(args.out)},
            "machine": machine_info(),
            "n_clusters": model.n_clusters,
            "n_subclusters": len(subs),
            "seconds_fit_subclusters": seconds_subclusters,
            "pooled_policies": [s.pooled.n for s in subs],
            "results": rows,
        },
    )
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
