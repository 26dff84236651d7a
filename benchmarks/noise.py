"""The reset-free spread benchmark per condition: observation noise as a deployed robot meets it.

A policy's outcome from a reset is one sample; run back to back without a reset (one action
starting where the previous left the robot), the same policy gives a spread of outcomes
(clusterte.sim.reset_free). Per condition (the intact robot, then every entry of
configs/conditions/evaluation.yaml, world.yaml and novel.yaml, un-jittered, deduplicated by spec
ignoring the name) this measures, on ``--policies`` anchor elites (tests/data/anchor/, 100 elites;
drawn by ``noise_policies`` with ``noise_policy_rng(--seed)`` = ``default_rng([seed, 13])``) over
``--chains`` reset-free chains (``chain_seeds(--seed, S)``) with ``measure_reset_free``:

- the reset-free spread: ``noise_var()`` as an sd per dim (dx, dy in m, dyaw in rad) and its ratio
  to the configured default noise sd (``sqrt(KernelConfig().noise_var)``: 0.01 m, 0.01 m, 0.032 rad);
- the flip rate reset-free (``flip_rate()``) and from a reset (``evaluate_batch``, same policies);
- the offset of the from-reset table (the ``oracle`` prior) from what the robot meets reset-free:
  the mean over policies of |reset-free mean - from-reset outcome| in (dx, dy), in m and in units
  of the reset-free xy sd (``sqrt(var_dx + var_dy)``);
- stability (S >= 3): the sd estimated from chains 0..1 over that from all S chains, per dim.

Cost: conditions x (S x (P + 1) + P) rollouts (one warm-up action per chain), ~0.15 s each per
core at configs/quick.yaml's physics. Chains of a condition run in parallel (one per worker), so on
2 workers S = 3 takes as long as S = 4. Defaults (P = 16, S = 3, 22 distinct conditions: 1474
rollouts) took 88-106 s on 2 cores (~2.3 min at 0.15 s per rollout); ``--quick`` (P = 6: every
condition, fewer policies) about half of that.

The spread is the mean over policies of each policy's variance, so a few erratic policies weigh
in; the median over policies of the per-policy sd is reported too (``median_policy_sd``).

    python benchmarks/noise.py [--config configs/quick.yaml] [--policies 16] [--chains 3] \
        [--seed 0] [--workers 2] [--select REGEX] [--quick] [--out benchmarks/results/noise.json]
"""

from __future__ import annotations

import argparse
import math
import re
import sys
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from _results import jsonable, machine_info, write_json_atomic  # noqa: E402
from anchor import FIXTURE, load_archives  # noqa: E402

from clusterte._angles import wrap_angle  # noqa: E402
from clusterte.config import KernelConfig, load_config  # noqa: E402
from clusterte.seeding import chain_seeds, noise_policy_rng  # noqa: E402
from clusterte.sim.conditions import (  # noqa: E402
    ConditionSpec,
    load_condition_list,
    load_distribution,
)
from clusterte.sim.evaluator import evaluate_batch, shutdown_pools  # noqa: E402
from clusterte.sim.reset_free import (  # noqa: E402
    NOISE_FLOOR,
    ResetFreeOutcomes,
    measure_reset_free,
    noise_policies,
)
from clusterte.sim.world import SimSettings  # noqa: E402

CONDITION_FILES = (
    ("evaluation", "configs/conditions/evaluation.yaml", "distribution"),
    ("world", "configs/conditions/world.yaml", "distribution"),
    ("novel", "configs/conditions/novel.yaml", "list"),
)
DIMS = ("dx", "dy", "dyaw")
QUICK_POLICIES = 6
SEC_PER_ROLLOUT = 0.15  # per core at configs/quick.yaml's physics (for the printed estimate)


# --- inputs ----------------------------------------------------------------------------------
def conditions(select: str | None = None) -> list[dict]:
    """Intact first, then each file's entries (un-jittered), deduplicated by spec sans name.

    Each item: ``spec``, ``sources`` (``file:name`` of every entry with that spec), ``name``
    (the first entry's).
    """
    entries: list[tuple[str, ConditionSpec]] = [("default", ConditionSpec())]
    for label, rel, kind in CONDITION_FILES:
        path = ROOT / rel
        if kind == "distribution":
            specs = [c.spec for c in load_distribution(path).conditions]
        else:
            specs = load_condition_list(path)
        entries += [(label, s) for s in specs]
    out: dict[str, dict] = {}
    for label, spec in entries:
        key = spec.content_hash()
        if key in out:
            out[key]["sources"].append(f"{label}:{spec.name}")
        else:
            out[key] = {"name": spec.name, "spec": spec, "sources": [f"{label}:{spec.name}"]}
    items = list(out.values())
    if select:
        items = [c for c in items if any(re.search(select, s) for s in c["sources"])]
    return items


def anchor_elites() -> tuple[np.ndarray, list[str]]:
    """The fixture's 100 elites pooled (archives in file order): params (100, 36), sources."""
    archives = load_archives(FIXTURE)
    params = np.concatenate([a.params for a in archives])
    sources = [f"{a.name}.dat: {s}" for a in archives for s in a.source]
    return params, sources


# --- measuring -------------------------------------------------------------------------------
def per_policy_sd(rf: ResetFreeOutcomes) -> np.ndarray:
    """Each policy's sd over the chains, shape (P, 3) (dyaw about its circular mean)."""
    y = rf.outcomes.copy()
    y[..., 2] = wrap_angle(y[..., 2] - rf.mean()[None, :, 2])
    y[~np.isfinite(y).all(axis=2)] = np.nan
    enough = np.isfinite(y[..., 0]).sum(0) >= 2
    out = np.full(y.shape[1:], np.nan)
    out[enough] = np.nanstd(y[:, enough], axis=0, ddof=1)
    return out


def _nanmedian(a: np.ndarray) -> np.ndarray:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # an all-NaN column is NaN
        return np.nanmedian(a, axis=0)


def summarize(rf: ResetFreeOutcomes, reset_outcomes: np.ndarray, reset_flipped: np.ndarray):
    default_sd = np.sqrt(np.asarray(KernelConfig().noise_var, dtype=float))
    var = rf.noise_var()
    sd = np.sqrt(var)
    mean = rf.mean()
    diff = np.linalg.norm(mean[:, :2] - reset_outcomes[:, :2], axis=1)
    ok = np.isfinite(diff)
    offset = float(diff[ok].mean()) if ok.any() else math.nan
    sd_xy = float(math.sqrt(var[0] + var[1]))
    policy_sd = per_policy_sd(rf)
    row = {
        "noise_var": var,
        "sd": sd,
        "sd_ratio_to_default": sd / default_sd,
        "at_floor": var <= np.asarray(NOISE_FLOOR),
        "policy_sd": policy_sd,  # (P, 3), null where fewer than 2 finite chains
        "median_policy_sd": _nanmedian(policy_sd),
        "flip_rate_reset_free": rf.flip_rate(),
        "flip_rate_from_reset": float(np.mean(reset_flipped)),
        "mean_abs_offset_xy": offset,
        "mean_abs_offset_xy_over_sd_xy": offset / sd_xy,
        "n_policies_offset": int(ok.sum()),
        "stability_sd_ratio_2_over_all": None,
    }
    if rf.n_chains >= 3:
        two = ResetFreeOutcomes(rf.policy_ids, rf.outcomes[:2], rf.flipped[:2])
        row["sd_2_chains"] = np.sqrt(two.noise_var())
        row["stability_sd_ratio_2_over_all"] = row["sd_2_chains"] / sd
    return row


def measure(cond: dict, settings: SimSettings, params, ids, seeds, workers: int) -> dict:
    spec: ConditionSpec = cond["spec"]
    t0 = time.perf_counter()
    rf = measure_reset_free(spec.model_dump_json(), settings, params, ids, seeds, workers)
    t_rf = time.perf_counter() - t0
    reset = evaluate_batch(params[ids], spec, settings, workers=workers)
    reset_out = reset.outcomes.copy()
    reset_out[reset.nonfinite] = np.nan
    row = summarize(rf, reset_out, reset.flipped)
    row |= {
        "name": cond["name"],
        "sources": cond["sources"],
        "spec": spec.model_dump(mode="json"),
        "seconds_reset_free": t_rf,
        "seconds": time.perf_counter() - t0,
        "reset_free_outcomes": rf.outcomes,  # (S, P, 3), NaN -> null
        "reset_free_flipped": rf.flipped,
        "reset_free_mean": rf.mean(),
        "from_reset_outcomes": reset_out,
        "from_reset_flipped": reset.flipped,
        "from_reset_nonfinite": reset.nonfinite,
    }
    return row


# --- printing --------------------------------------------------------------------------------
def fmt(x, spec: str) -> str:
    if x is None or (isinstance(x, float | np.floating) and not math.isfinite(x)):
        return "n/a"
    return format(x, spec)


def markdown_table(rows: list[dict], n_chains: int) -> str:
    headers = [
        "condition",
        "sd dx m",
        "sd dy m",
        "sd dyaw rad",
        "sd / default (dx, dy, dyaw)",
        "median policy sd dx / dy m",
        "flip rf",
        "flip reset",
        "offset rf vs reset xy m",
        "offset / sd_xy",
    ]
    if n_chains >= 3:
        headers.append("sd 2 / all chains (dx, dy, dyaw)")
    lines = [
        "| " + " | ".join(headers) + " |",
        "| " + " | ".join(["---"] + ["---:"] * (len(headers) - 1)) + " |",
    ]
    for r in rows:
        sd, ratio = r["sd"], r["sd_ratio_to_default"]
        cells = [
            r["name"],
            fmt(sd[0], ".4f"),
            fmt(sd[1], ".4f"),
            fmt(sd[2], ".4f"),
            " / ".join(fmt(v, ".1f") for v in ratio),
            " / ".join(fmt(v, ".3f") for v in r["median_policy_sd"][:2]),
            fmt(r["flip_rate_reset_free"], ".0%"),
            fmt(r["flip_rate_from_reset"], ".0%"),
            fmt(r["mean_abs_offset_xy"], ".3f"),
            fmt(r["mean_abs_offset_xy_over_sd_xy"], ".1f"),
        ]
        if n_chains >= 3:
            cells.append(" / ".join(fmt(v, ".2f") for v in r["stability_sd_ratio_2_over_all"]))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        epilog="Cost: conditions x (S x (P + 1) + P) rollouts, ~0.15 s each per core; the "
        "defaults (22 conditions, P = 16, S = 3, 1474 rollouts) take ~1.5-2.5 min on 2 cores.",
    )
    ap.add_argument(
        "--config",
        type=Path,
        default=ROOT / "configs/quick.yaml",
        help="experiment config whose sim settings are used (default: configs/quick.yaml)",
    )
    ap.add_argument(
        "--policies",
        type=int,
        default=None,
        help=f"P, anchor elites measured per condition (default 16; --quick: {QUICK_POLICIES})",
    )
    ap.add_argument(
        "--chains", type=int, default=3, help="S, reset-free chains (>= 2; >= 3 for stability)"
    )
    ap.add_argument(
        "--seed", type=int, default=0, help="seed of the policy draw and of the chain seeds"
    )
    ap.add_argument("--workers", type=int, default=2, help="local worker processes (default 2)")
    ap.add_argument(
        "--select", default=None, help="regex on 'file:name' of the conditions, e.g. 'slope|hill'"
    )
    ap.add_argument(
        "--quick",
        action="store_true",
        help=f"{QUICK_POLICIES} policies instead of 16 (a smoke run)",
    )
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks/results/noise.json")
    args = ap.parse_args(argv)
    n_pol = args.policies if args.policies is not None else (QUICK_POLICIES if args.quick else 16)
    if args.chains < 2:
        ap.error("--chains must be at least 2 (a spread needs two samples)")
    if n_pol < 1:
        ap.error("--policies must be at least 1")

    settings = load_config(args.config).sim.settings()
    params, sources = anchor_elites()
    ids = noise_policies(len(params), n_pol, noise_policy_rng(args.seed))
    seeds = chain_seeds(args.seed, args.chains)
    conds = conditions(args.select)
    if not conds:
        raise SystemExit(f"no condition matches --select {args.select!r}")
    n_roll = len(conds) * (args.chains * (len(ids) + 1) + len(ids))
    rounds = math.ceil(args.chains / max(args.workers, 1))
    est = (
        len(conds)
        * SEC_PER_ROLLOUT
        * (rounds * (len(ids) + 1) + math.ceil(len(ids) / max(args.workers, 1)))
    )
    log(
        f"noise: {len(conds)} conditions x ({args.chains} chains x ({len(ids)} + 1) + {len(ids)}) "
        f"= {n_roll} rollouts, {args.workers} workers, ~{est / 60:.1f} min estimated"
    )
    log(f"  sim: {settings}")
    t_start = time.perf_counter()
    rows = []
    try:
        for i, cond in enumerate(conds):
            row = measure(cond, settings, params, ids, seeds, args.workers)
            rows.append(row)
            sd = row["sd"]
            log(
                f"  [{i + 1:2d}/{len(conds)}] {cond['name']:<28} sd {sd[0]:.4f} {sd[1]:.4f} "
                f"{sd[2]:.4f}  flips rf {row['flip_rate_reset_free']:.0%} "
                f"reset {row['flip_rate_from_reset']:.0%}  {row['seconds']:.1f} s"
            )
    finally:
        shutdown_pools()
    wall = time.perf_counter() - t_start

    table = markdown_table(rows, args.chains)
    print(
        f"\nReset-free spread per condition: {len(ids)} anchor elites x {args.chains} chains, "
        f"sim {args.config.name if args.config.is_absolute() else args.config} "
        f"(dt {settings.timestep:.5f} s, {settings.solver_iterations} iterations); default "
        f"noise sd = {', '.join(f'{v:.4f}' for v in np.sqrt(KernelConfig().noise_var))}\n"
    )
    print(table)
    result = {
        "benchmark": "noise",
        "settings": {
            "config": str(args.config.resolve().relative_to(ROOT))
            if args.config.resolve().is_relative_to(ROOT)
            else str(args.config),
            "sim": vars(settings),
            "n_policies": len(ids),
            "n_chains": args.chains,
            "seed": args.seed,
            "chain_seeds": seeds,
            "policy_ids": ids,
            "policy_sources": [sources[i] for i in ids],
            "policy_pool": f"{FIXTURE.relative_to(ROOT)} ({len(params)} elites, pooled in file "
            "order)",
            "workers": args.workers,
            "condition_files": [rel for _, rel, _ in CONDITION_FILES],
            "select": args.select,
            "default_noise_var": KernelConfig().noise_var,
            "noise_floor": NOISE_FLOOR,
            "n_rollouts": n_roll,
        },
        "machine": machine_info(),
        "conditions": {r["name"]: r for r in rows},
        "table_markdown": table,
        "wall_seconds": wall,
    }
    write_json_atomic(args.out, jsonable(result), allow_nan=False)
    print(f"\nwrote {args.out} ({wall:.0f} s wall, {n_roll} rollouts)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
