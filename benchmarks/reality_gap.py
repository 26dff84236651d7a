"""The reality gap: how far the design simulator's outcomes are from a deployed robot's.

For the INTACT robot, on ``--elites`` anchor elites (tests/data/anchor/block_None_friction_1.dat,
APROL's intact pexod archive), each policy's from-reset outcome in the design simulator (the
``sim:`` settings of ``--config``, default configs/quick.yaml: 1/120 s, 50 solver iterations) is
the prediction; the same policy's from-reset outcome in a reality (clusterte.sim.reality) is what
a deployed robot meets. Per row: the mean and median Euclidean (dx, dy) error (m), the mean
|dyaw| error (rad), over policies valid in both; the robot's walk length (mean |(dx, dy)|) in the
reality over the design's; the flip rate. Rows:

- ``chaos floor``: the design simulator against itself, started 1 mm off in x (contact chaos
  bounds any agreement; a reality below it is no gap at all);
- each factor of the proposed reality alone at its systematic value (``physics`` = timestep and
  solver iterations together, ``contact`` = contact stiffness and damping together; ``odometry``
  = the design's outcomes measured through the odometry noise);
- ``all systematic``: every factor together (no jitter, exact odometry);
- ``deployed robots``: the full proposed model (systematic + per-robot jitter + odometry) on
  ``--robots`` robots (``reality_rng(--seed, k)``), each running every elite; errors pooled.

The proposed reality, for a ``reality:`` config section (values a real pexod plausibly differs
by from its pybullet model; chosen so the combined gap is well above the chaos floor while the
robot still walks, see the JSON's ``walk_ratio``)::

    reality:
      systematic:
        timestep: 0.0020833333333333333   # 1/480 s: reality is the converged limit of the sim
        solver_iterations: 100
        mass_scale: 1.15                  # cables, screws, battery: 15 % heavier than the CAD
        joint_damping: 0.025              # N m s/rad, gearbox back-drive (< the 1/120-s bound)
        servo_gain_scale: 0.8             # the servos track 20 % slower than modelled
        actuation_delay: 2                # 20 ms bus latency (2 control updates of 10 ms)
        link_friction_scale: 0.8          # worn feet: friction 0.4 instead of 0.5
        restitution: 0.1                  # slightly bouncy rubber feet
        contact_stiffness: 10000.0        # N/m: compliant feet (~1 mm sink under the robot)
        contact_damping: 150.0            # N s/m
      jitter:                             # sd per robot around the systematic value
        mass_scale: 0.03
        joint_damping: 0.003
        servo_gain_scale: 0.05
        actuation_delay: 0.5              # rounded: mostly 2, sometimes 1 or 3
        link_friction_scale: 0.1
        contact_stiffness: 2000.0
      odometry_noise: [0.01, 0.01, 0.02]  # m, m, rad per measured action

Cost: 40 elites x (9 rollouts at the design's physics, ~0.1 s each, and 7 at 1/480 s with 100
iterations, ~0.5 s each: physics, all systematic, 5 robots) on ``--workers`` processes
(clusterte.sim.evaluator.evaluate_batch): about 2.5 minutes on 2 cores.

    python benchmarks/reality_gap.py [--config configs/quick.yaml] [--elites 40] [--robots 5] \
        [--seed 0] [--workers 2] [--out benchmarks/results/reality_gap.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from _results import jsonable, machine_info, write_json_atomic  # noqa: E402
from anchor import CEILING_POSE, FIXTURE, load_archives, run  # noqa: E402

from clusterte._angles import wrap_angle  # noqa: E402
from clusterte.config import RealityConfig, load_config  # noqa: E402
from clusterte.seeding import reality_rng  # noqa: E402
from clusterte.sim.conditions import ConditionSpec  # noqa: E402
from clusterte.sim.evaluator import evaluate_batch, shutdown_pools  # noqa: E402
from clusterte.sim.reality import RealityModel  # noqa: E402
from clusterte.sim.world import SimSettings  # noqa: E402

INTACT_ARCHIVE = "block_None_friction_1"


def _docstring_block() -> str:
    """The commented ``reality:`` block of this module's docstring, dedented."""
    lines = __doc__.splitlines()
    start = lines.index("    reality:")
    end = next(i for i in range(start, len(lines)) if not lines[i].strip())
    return textwrap.dedent("\n".join(lines[start:end])) + "\n"


#: The proposed reality, as a config section would give it (the docstring's block).
REALITY_YAML = _docstring_block()
PROPOSED: RealityModel = RealityConfig(**yaml.safe_load(REALITY_YAML)["reality"]).model()

# Factors that only make sense together: one row each.
GROUPS = {
    "physics": ("timestep", "solver_iterations"),
    "contact": ("contact_stiffness", "contact_damping"),
}


def single_factor_rows(model: RealityModel) -> dict[str, RealityModel]:
    """One systematic-only model per factor (grouped factors together), in FACTORS order."""
    rows: dict[str, RealityModel] = {}
    done: set[str] = set()
    for name, value in model.systematic.items():
        if name in done:
            continue
        group = next((g for g, members in GROUPS.items() if name in members), None)
        members = GROUPS[group] if group else (name,)
        done |= set(members)
        label = f"{group} ({', '.join(f'{m} {model.systematic[m]:.4g}' for m in members)})"
        rows[label if group else f"{name} {value:.4g}"] = RealityModel(
            {m: model.systematic[m] for m in members}
        )
    return rows


def gap(design: np.ndarray, reality: np.ndarray) -> dict:
    """Prediction error of ``design`` rows (n, 9) for ``reality`` rows (n, 9) (anchor.run's
    layout: dx, dy, dyaw, end pose, flipped, body contact, nonfinite)."""
    ok = (design[:, 6] == 0) & (reality[:, 6] == 0)
    ok &= np.isfinite(design[:, :3]).all(1) & np.isfinite(reality[:, :3]).all(1)
    err = np.linalg.norm(reality[ok, :2] - design[ok, :2], axis=1)
    yaw = np.abs(wrap_angle(reality[ok, 2] - design[ok, 2]))
    walk_d = np.linalg.norm(design[design[:, 6] == 0, :2], axis=1)
    walk_r = np.linalg.norm(reality[reality[:, 6] == 0, :2], axis=1)
    return {
        "n": int(len(design)),
        "n_valid": int(ok.sum()),
        "xy_error_mean": float(err.mean()) if len(err) else None,
        "xy_error_median": float(np.median(err)) if len(err) else None,
        "xy_error_p90": float(np.percentile(err, 90)) if len(err) else None,
        "dyaw_error_mean": float(yaw.mean()) if len(yaw) else None,
        "walk_mean": float(walk_r.mean()) if len(walk_r) else None,
        "walk_design_mean": float(walk_d.mean()) if len(walk_d) else None,
        "walk_ratio": float(walk_r.mean() / walk_d.mean()) if len(walk_r) else None,
        "flip_rate": float((reality[:, 6] > 0).mean()),
    }


def as_rows(batch) -> np.ndarray:
    """An evaluate_batch result as anchor.run's (n, 9) rows (end pose unknown: NaN)."""
    n = len(batch.outcomes)
    return np.column_stack(
        [batch.outcomes, np.full((n, 3), np.nan), batch.flipped, batch.body_contact,
         batch.nonfinite]
    ).astype(float)  # fmt: skip


def evaluate(params: np.ndarray, settings: SimSettings, workers: int) -> np.ndarray:
    return as_rows(evaluate_batch(params, ConditionSpec(), settings, workers=workers))


def measured(rows: np.ndarray, model: RealityModel, rng: np.random.Generator) -> np.ndarray:
    out = rows.copy()
    out[:, :3] = model.measure(rows[:, :3], rng)
    return out


def fmt(x, spec: str) -> str:
    return "n/a" if x is None else format(x, spec)


def markdown(rows: dict[str, dict], floor: float | None) -> str:
    head = (
        "| reality | xy error mean (m) | median (m) | x floor | dyaw error (rad) "
        "| walk (m) | walk vs design | flips | s |\n|---|---:|---:|---:|---:|---:|---:|---:|---:|"
    )
    lines = [head]
    for name, r in rows.items():
        ratio = r["xy_error_mean"] / floor if floor and r["xy_error_mean"] is not None else None
        lines.append(
            f"| {name} | {fmt(r['xy_error_mean'], '.3f')} | {fmt(r['xy_error_median'], '.3f')} "
            f"| {fmt(ratio, '.1f')} | {fmt(r['dyaw_error_mean'], '.3f')} "
            f"| {fmt(r['walk_mean'], '.3f')} | {fmt(r['walk_ratio'], '.2f')} "
            f"| {r['flip_rate']:.0%} | {r['seconds']:.0f} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__.splitlines()[0],
        epilog=__doc__.split("\n", 2)[2],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("--config", type=Path, default=ROOT / "configs/quick.yaml")
    ap.add_argument("--archives", type=Path, default=FIXTURE)
    ap.add_argument("--elites", type=int, default=40, help="intact anchor elites (fixture: 40)")
    ap.add_argument(
        "--robots", type=int, default=5, help="deployed robots of the full model (0: skip)"
    )
    ap.add_argument("--seed", type=int, default=0, help="reality_rng(seed, robot)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks/results/reality_gap.json")
    args = ap.parse_args(argv)

    archive = next((a for a in load_archives(args.archives, select=INTACT_ARCHIVE + "$")), None)
    if archive is None:
        raise SystemExit(f"{args.archives}: no {INTACT_ARCHIVE} archive")
    params = archive.params[: args.elites]
    design = load_config(args.config).sim.settings()
    t_start = time.perf_counter()
    rows: dict[str, dict] = {}
    settings_of: dict[str, dict] = {}

    def record(name: str, result: dict, t0: float, settings: SimSettings | None) -> None:
        result["seconds"] = time.perf_counter() - t0
        rows[name] = result
        if settings is not None:
            settings_of[name] = dataclasses.asdict(settings)
        print(
            f"  {name:<46} xy {fmt(result['xy_error_mean'], '.3f')} m, dyaw "
            f"{fmt(result['dyaw_error_mean'], '.3f')}, walk x{fmt(result['walk_ratio'], '.2f')}, "
            f"flips {result['flip_rate']:.0%}  ({result['seconds']:.0f} s)",
            flush=True,
        )

    print(
        f"reality gap: {len(params)} intact anchor elites, design sim of {args.config.name} "
        f"(dt {design.timestep:.4g} s, {design.solver_iterations} iterations), "
        f"{args.workers} workers",
        flush=True,
    )
    try:
        t0 = time.perf_counter()
        base = evaluate(params, design, args.workers)
        print(f"  design: {time.perf_counter() - t0:.0f} s", flush=True)
        t0 = time.perf_counter()
        moved = run(params, ConditionSpec(), design, args.workers, CEILING_POSE)
        record("chaos floor: design +1 mm", gap(base, moved), t0, design)
        for name, model in single_factor_rows(PROPOSED).items():
            t0 = time.perf_counter()
            s = model.robot_settings(design, np.random.default_rng(0))  # systematic: no draws
            record(name, gap(base, evaluate(params, s, args.workers)), t0, s)
        t0 = time.perf_counter()
        odo = RealityModel(odometry_noise=PROPOSED.odometry_noise)
        noise = ", ".join(f"{v:g}" for v in PROPOSED.odometry_noise)
        record(
            f"odometry ({noise})",
            gap(base, measured(base, odo, reality_rng(args.seed, 0))),
            t0,
            None,
        )
        t0 = time.perf_counter()
        systematic = RealityModel(dict(PROPOSED.systematic))
        s = systematic.robot_settings(design, np.random.default_rng(0))
        record("all systematic", gap(base, evaluate(params, s, args.workers)), t0, s)
        if args.robots:
            t0 = time.perf_counter()
            parts = []
            robots = []
            for k in range(args.robots):
                rng = reality_rng(args.seed, k)
                s = PROPOSED.robot_settings(design, rng)
                robots.append(dataclasses.asdict(s))
                parts.append(measured(evaluate(params, s, args.workers), PROPOSED, rng))
            name = f"deployed robots ({args.robots}: + jitter + odometry)"
            record(name, gap(np.tile(base, (args.robots, 1)), np.concatenate(parts)), t0, None)
            settings_of[name] = robots
    finally:
        shutdown_pools()
    total = time.perf_counter() - t_start
    floor = rows["chaos floor: design +1 mm"]["xy_error_mean"]
    table = markdown(rows, floor)
    print()
    print(table)
    print(
        f"\ndesign walk: mean |xy| {rows['chaos floor: design +1 mm']['walk_design_mean']:.3f} m "
        f"over {len(params)} elites; total {total:.0f} s"
    )
    result = {
        "benchmark": "reality_gap",
        "args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
        "archive": {"name": archive.name, "n": int(len(params)), "source": archive.source[:]},
        "design_settings": dataclasses.asdict(design),
        "proposed_reality": PROPOSED.as_dict(),
        "proposed_reality_yaml": REALITY_YAML,
        "rows": rows,
        "settings": settings_of,
        "table_markdown": table,
        "machine": machine_info(),
        "total_seconds": total,
    }
    write_json_atomic(args.out, jsonable(result), allow_nan=False)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
