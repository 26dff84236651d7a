"""Benchmark the pybullet hexapod simulator: timestep choice, control overhead, parallel speedup.

(1) Timestep selection. ``--policies`` random policies (``default_rng(0).random((N, 36))``),
    intact robot, each from a reset, at the reference setting (dt = 1/240 s, 50 solver
    iterations) and at candidate (dt, iterations) settings. Per candidate: ms per rollout (the
    median over the policies, timed serially in this process), Pearson correlation of dx, dy and
    dyaw with the reference (over rollouts valid in both) and the flip rate. The *ceiling* is the
    reference against itself with the start moved by 1 mm in x: contact chaos bounds how well any
    setting can agree with the reference. Outcomes come from ``evaluate_batch(workers=2)``; the
    serial timing pass also checks that they are identical to serial ones.
(2) Overhead vs bare physics, at the default ``SimSettings()``: ms per ``rollout_from_reset``
    vs ``bare_steps(n)`` (n = physics steps of one rollout, from a reset, a standing robot) and
    vs a "replay" loop (stepSimulation plus one setJointMotorControlArray per control tick with
    precomputed targets: the minimum any controller must do, same motion as the rollout).
    Target: rollout / bare <= 1.15.
(3) Parallel speedup: ``evaluate_batch`` of 64 policies at workers=1 vs workers=2 (warm pool),
    against the machine's ceiling: two spawned processes doing bare physics (32 x (reset + the steps
    of one rollout) each) in parallel vs one process doing both halves in series. Repeats are
    interleaved and medians reported. Target: speedup / ceiling >= 0.9.

    python benchmarks/sim.py [--quick] [--policies 200] [--repeats 3] \
        [--out benchmarks/results/sim.json]

Every part runs at ``SimSettings()`` (the defaults: the anchor's pexod, docs/anchor.md) unless
the model is set on the command line: ``--legacy`` (the robot of the first session),
``--anchor servo friction`` (the legacy robot with some of the anchor's options) and
``--set FIELD=VALUE`` (any SimSettings field but timestep / solver_iterations, which (1) varies). ``--parts 1`` runs only (1); ``--workers`` sets (1)'s pool (default 2).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import multiprocessing as mp
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pybullet as pb

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _results import jsonable, machine_info, write_json_atomic  # noqa: E402

from clusterte.sim.conditions import ConditionSpec  # noqa: E402
from clusterte.sim.controller import N_SAMPLES, joint_table  # noqa: E402
from clusterte.sim.evaluator import (  # noqa: E402
    _world_for,
    evaluate_batch,
    process_pool,
    shutdown_pools,
)
from clusterte.sim.world import ANCHOR_OPTIONS, HexapodWorld, SimSettings  # noqa: E402

REFERENCE = (1 / 240, 50)
CANDIDATES = [
    (1 / 240, 30),
    (1 / 240, 20),
    (1 / 200, 20),
    (1 / 120, 50),
    (1 / 120, 30),
    (1 / 120, 20),
    (1 / 100, 20),
]
CEILING_POSE = (0.001, 0.0, 0.0)
TARGET_OVERHEAD = 1.15
TARGET_EFFICIENCY = 0.9
TARGET_CORRELATION = 0.95
MIN_CONCLUSIVE_CEILING = 1.5  # below this the machine had no spare core: (3) says nothing


# --- helpers -----------------------------------------------------------------------------------
# The model every part runs (set from the command line in main; default: SimSettings()).
BASE = SimSettings()


def settings_for(timestep: float, iterations: int) -> SimSettings:
    return dataclasses.replace(BASE, timestep=timestep, solver_iterations=iterations)


def base_settings(
    anchor: list[str] | None, assignments: list[str], legacy: bool = False
) -> SimSettings:
    """SimSettings from ``--legacy``, ``--anchor [GROUP ...]`` and ``--set FIELD=VALUE``."""
    fields: dict = {}
    if legacy or anchor is not None:
        fields = vars(SimSettings.legacy()).copy()
        del fields["timestep"], fields["solver_iterations"]
    if anchor is not None:
        for group in anchor or ANCHOR_OPTIONS:
            if group not in ANCHOR_OPTIONS:
                raise SystemExit(f"--anchor {group}: not one of {list(ANCHOR_OPTIONS)}")
            fields |= ANCHOR_OPTIONS[group]
    types = {f.name: f.type for f in dataclasses.fields(SimSettings)}
    for a in assignments:
        key, sep, value = a.partition("=")
        if not sep or key not in types or key in ("timestep", "solver_iterations"):
            raise SystemExit(f"--set {a}: expected FIELD=VALUE with FIELD in {sorted(types)}")
        default = getattr(SimSettings(), key)
        fields[key] = type(default)(value) if not isinstance(default, str) else value
    return SimSettings(**fields)


def label(timestep: float, iterations: int) -> str:
    return f"dt=1/{round(1 / timestep)} it={iterations}"


def pearson(a: np.ndarray, b: np.ndarray) -> float:
    if len(a) < 3 or np.std(a) == 0 or np.std(b) == 0:
        return float("nan")
    return float(np.corrcoef(a, b)[0, 1])


def n_steps(s: SimSettings) -> int:
    """Physics steps of one rollout, as HexapodWorld._run counts them."""
    return round(s.policy_duration / s.timestep) + round(s.settle_duration / s.timestep)


def fmt(x: float | None, spec: str) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "n/a"
    return format(x, spec)


def print_table(headers: list[str], rows: list[list[str]]) -> None:
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(headers)]
    line = "  ".join(
        h.rjust(w) if i else h.ljust(w)
        for i, (h, w) in enumerate(zip(headers, widths, strict=True))
    )
    print(line)
    print("-" * len(line))
    for r in rows:
        print(
            "  ".join(
                c.rjust(w) if i else c.ljust(w)
                for i, (c, w) in enumerate(zip(r, widths, strict=True))
            )
        )


# --- pool / process workers (module level: picklable under spawn) ------------------------------
def perturbed_chunk(settings: SimSettings, params: np.ndarray, pose: tuple) -> np.ndarray:
    """Like evaluator.evaluate_chunk, but from ``pose``: rows (dx, dy, dyaw, flipped, nonfinite)."""
    world = _world_for(ConditionSpec(), settings)
    out = []
    for p in np.asarray(params, dtype=float):
        r = world.rollout_from_reset(p, pose)
        out.append((r.dx, r.dy, r.dyaw, float(r.flipped), float(r.nonfinite)))
    return np.array(out).reshape(-1, 5)


def perturbed_batch(settings: SimSettings, params: np.ndarray, pose: tuple, workers: int):
    pool = process_pool(workers)
    chunks = [params[i : i + 8] for i in range(0, len(params), 8)]
    parts = [f.result() for f in [pool.submit(perturbed_chunk, settings, c, pose) for c in chunks]]
    a = np.concatenate(parts)
    return a[:, :3], a[:, 3].astype(bool), a[:, 4].astype(bool)


def stand(world: HexapodWorld) -> None:
    """Reset for bare steps: a robot whose motors hold the neutral pose.

    The legacy rollout ends with the neutral hold, so its motors keep those targets (nothing to
    send, as before); after a settle-then-act rollout they would hold the policy's last targets.
    """
    world.reset()
    s = world.settings
    if s.protocol == "settle_then_act" or s.servo == "velocity":
        _motor_call(world)([0.0] * int(world._powered.sum()))


def bare_worker(conn, settings: SimSettings, warm_params: np.ndarray) -> None:
    """A process holding one world; on ("run", n, times) it does ``times`` x (reset, n steps)."""
    world = HexapodWorld(ConditionSpec(), settings)
    world.rollout_from_reset(warm_params)  # same motor state as bare runs in this process's peers
    stand(world)
    world.bare_steps(100)
    conn.send("ready")
    while True:
        msg = conn.recv()
        if msg[0] == "stop":
            break
        _, n, times = msg
        t0 = time.perf_counter()
        for _ in range(times):
            stand(world)
            world.bare_steps(n)
        conn.send(time.perf_counter() - t0)
    world.close()
    conn.close()


# --- (1) timestep selection --------------------------------------------------------------------
def bench_selection(args, params: np.ndarray) -> dict:
    spec = ConditionSpec()
    ref_s = settings_for(*REFERENCE)
    configs = [("reference", REFERENCE)] + [("candidate", c) for c in CANDIDATES]
    runs: dict[str, dict] = {}
    for kind, (dt, it) in configs:
        s = settings_for(dt, it)
        name = label(dt, it)
        t0 = time.perf_counter()
        batch = evaluate_batch(params, spec, s, workers=args.workers)
        wall = time.perf_counter() - t0
        runs[name] = {
            "kind": kind,
            "timestep": dt,
            "solver_iterations": it,
            "steps_per_rollout": n_steps(s),
            "outcomes": batch.outcomes,
            "flipped": batch.flipped,
            "valid": batch.valid,
            "wall_s_workers2": wall,
        }
        print(
            f"  {name:<16} batch of {len(params)} at workers={args.workers}: {wall:.1f} s",
            flush=True,
        )
    # Serial timing pass in this process, interleaved over the settings (policy i runs at every
    # setting, in an order rotated by i) so the machine's load drifts hit them alike; it also
    # checks that the pool's outcomes are identical to serial ones.
    worlds = {label(dt, it): HexapodWorld(spec, settings_for(dt, it)) for _, (dt, it) in configs}
    for w in worlds.values():
        w.rollout_from_reset(params[0])  # warm
    names = list(worlds)
    times: dict[str, list[float]] = {n: [] for n in names}
    serial: dict[str, list[tuple]] = {n: [] for n in names}
    timed = params[: args.time_policies or len(params)]
    for i, p in enumerate(timed):
        for k in range(len(names)):
            name = names[(i + k) % len(names)]
            t1 = time.perf_counter()
            r = worlds[name].rollout_from_reset(p)
            times[name].append(time.perf_counter() - t1)
            serial[name].append((r.dx, r.dy, r.dyaw))
    for name, w in worlds.items():
        w.close()
        run = runs[name]
        run["ms_per_rollout"] = 1e3 * statistics.median(times[name])
        run["ms_per_rollout_mean"] = 1e3 * statistics.fmean(times[name])
        run["timed_policies"] = len(timed)
        run["pool_identical_to_serial"] = bool(
            np.array_equal(np.array(serial[name]), run["outcomes"][: len(timed)], equal_nan=True)
        )
        print(
            f"  {name:<16} {run['ms_per_rollout']:7.1f} ms/rollout (median of {len(timed)}); "
            f"pool identical to serial: {run['pool_identical_to_serial']}",
            flush=True,
        )
    # Ceiling: reference vs itself, start moved 1 mm in x.
    t0 = time.perf_counter()
    out, flipped, nonfinite = perturbed_batch(ref_s, params, CEILING_POSE, workers=args.workers)
    print(
        f"  ceiling (1 mm)   batch at workers={args.workers}: {time.perf_counter() - t0:.1f} s",
        flush=True,
    )
    ref_name = label(*REFERENCE)
    runs["ceiling"] = {
        "kind": "ceiling",
        "timestep": REFERENCE[0],
        "solver_iterations": REFERENCE[1],
        "steps_per_rollout": n_steps(ref_s),
        "start_pose": list(CEILING_POSE),
        "outcomes": out,
        "flipped": flipped,
        "valid": ~(flipped | nonfinite),
        "ms_per_rollout": runs[ref_name]["ms_per_rollout"],
    }

    ref = runs[ref_name]
    rows = []
    for name, run in runs.items():
        both = ref["valid"] & run["valid"]
        o, r0 = run["outcomes"][both], ref["outcomes"][both]
        dyaw_diff = np.asarray(
            (o[:, 2] - r0[:, 2] + np.pi) % (2 * np.pi) - np.pi
        )  # wrapped, for the RMSE
        row = {
            "name": name if name != "ceiling" else f"{ref_name} +1mm (ceiling)",
            "kind": run["kind"],
            "timestep": run["timestep"],
            "solver_iterations": run["solver_iterations"],
            "steps_per_rollout": run["steps_per_rollout"],
            "ms_per_rollout": run["ms_per_rollout"],
            "speedup_vs_reference": ref["ms_per_rollout"] / run["ms_per_rollout"],
            "n_valid_both": int(both.sum()),
            "corr_dx": pearson(o[:, 0], r0[:, 0]),
            "corr_dy": pearson(o[:, 1], r0[:, 1]),
            "corr_dyaw": pearson(o[:, 2], r0[:, 2]),
            "rmse_dx": float(np.sqrt(np.mean((o[:, 0] - r0[:, 0]) ** 2))) if both.any() else None,
            "rmse_dy": float(np.sqrt(np.mean((o[:, 1] - r0[:, 1]) ** 2))) if both.any() else None,
            "rmse_dyaw": float(np.sqrt(np.mean(dyaw_diff**2))) if both.any() else None,
            "flip_rate": float(run["flipped"].mean()),
            "invalid_rate": float((~run["valid"]).mean()),
            "std_dx": float(np.std(run["outcomes"][run["valid"], 0])),
            "std_dy": float(np.std(run["outcomes"][run["valid"], 1])),
            "std_dyaw": float(np.std(run["outcomes"][run["valid"], 2])),
        }
        for k in ("ms_per_rollout_mean", "timed_policies", "wall_s_workers2"):
            if k in run:
                row[k] = run[k]
        if "pool_identical_to_serial" in run:
            row["pool_identical_to_serial"] = run["pool_identical_to_serial"]
        if "start_pose" in run:
            row["start_pose"] = run["start_pose"]
        rows.append(row)
    ceiling = rows[-1]
    ceiling["ceiling_note"] = "reference vs itself with the start moved 1 mm in x"
    meets = [
        r["name"]
        for r in rows
        if r["kind"] == "candidate"
        and (r["corr_dx"] or 0) >= TARGET_CORRELATION
        and (r["corr_dy"] or 0) >= TARGET_CORRELATION
    ]
    passing = [r for r in rows if r["name"] in meets]
    fastest = min(passing, key=lambda r: r["ms_per_rollout"])["name"] if passing else None
    return {
        "policies": len(params),
        "reference": ref_name,
        "rows": rows,
        "ceiling": {
            k: ceiling[k]
            for k in ("corr_dx", "corr_dy", "corr_dyaw", "rmse_dx", "rmse_dy", "n_valid_both")
        },
        "reference_std_dx": rows[0]["std_dx"],
        "reference_std_dy": rows[0]["std_dy"],
        "reference_std_dyaw": rows[0]["std_dyaw"],
        "target_correlation": TARGET_CORRELATION,
        "candidates_meeting_target": meets,
        "fastest_candidate_meeting_target": fastest,
    }


# --- (2) overhead vs bare physics --------------------------------------------------------------
def replay_plan(world: HexapodWorld, params: np.ndarray) -> list[list[float] | None]:
    """Per physics step: the motor targets to send before it, or None when unchanged.

    As _run sends them: follows the settings' protocol and smoothing.
    """
    s = world.settings
    table = joint_table(params, s.smoothing)[world._rows]
    table[world._blocked] = 0.0
    ptable = table[world._powered]
    n_policy = round(s.policy_duration / s.timestep)
    n_settle = round(s.settle_duration / s.timestep)
    hold = [0.0] * len(ptable)
    phases = [(ptable, n_policy), (None, n_settle)]
    if s.protocol == "settle_then_act":
        phases.reverse()
    plan: list[list[float] | None] = []
    for tab, n in phases:
        last = -1
        for k in range(n):
            col = int(k * s.timestep * N_SAMPLES) % N_SAMPLES if tab is not None else -2
            if col != last:
                plan.append([float(v) for v in tab[:, col]] if col >= 0 else hold)
                last = col
            else:
                plan.append(None)
    return plan


def _motor_call(world: HexapodWorld):
    """A function(targets) sending one motor command as HexapodWorld._drive does.

    For the velocity servo it first sets the motors' velocity clamp (which persists).
    """
    c, robot, s = world.client, world._robot, world.settings
    powered = [j for j, on in zip(world._joints, world._powered, strict=True) if on]
    forces = [float(f) for f in world._forces[world._powered]]
    gains = [s.servo_gain * s.timestep] * len(powered)
    extra = {}
    if s.servo == "velocity":
        extra = {"velocityGains": [1.0] * len(powered)}
        for j, f in zip(powered, forces, strict=True):
            pb.setJointMotorControl2(robot, j, pb.POSITION_CONTROL, targetPosition=0.0, force=f,
                positionGain=gains[0], velocityGain=1.0, maxVelocity=s.servo_max_velocity,
                physicsClientId=c)  # fmt: skip
    ctrl, pos = pb.setJointMotorControlArray, pb.POSITION_CONTROL

    def send(targets):
        ctrl(robot, powered, pos, targetPositions=targets, forces=forces,
             positionGains=gains, physicsClientId=c, **extra)  # fmt: skip

    return send


def replay(world: HexapodWorld, plan: list[list[float] | None]) -> None:
    c = world.client
    send, step = _motor_call(world), pb.stepSimulation
    for targets in plan:
        if targets is not None:
            send(targets)
        step(physicsClientId=c)


def mean_contacts(world: HexapodWorld, plan: list[list[float] | None] | None, n: int) -> float:
    """Mean contact points of the robot per step: replaying ``plan``, or ``n`` bare steps."""
    c, robot = world.client, world._robot
    send = _motor_call(world)
    stand(world)
    total = 0
    for step in range(n):
        targets = plan[step] if plan is not None else None
        if targets is not None:
            send(targets)
        pb.stepSimulation(physicsClientId=c)
        total += len(pb.getContactPoints(bodyA=robot, physicsClientId=c))
    return total / n


def bench_overhead(args, params: np.ndarray) -> dict:
    s = BASE
    n = n_steps(s)
    world = HexapodWorld(ConditionSpec(), s)
    plans = [replay_plan(world, p) for p in params]
    world.rollout_from_reset(params[0])  # warm; leaves the motors holding the neutral pose
    t_roll, t_bare, t_replay, max_diff = [], [], [], 0.0
    for _ in range(args.repeats):
        for p, plan in zip(params, plans, strict=True):
            t0 = time.perf_counter()
            r = world.rollout_from_reset(p)
            t_roll.append(time.perf_counter() - t0)

            stand(world)
            t0 = time.perf_counter()
            world.bare_steps(n)
            t_bare.append(time.perf_counter() - t0)

            world.reset()
            t0 = time.perf_counter()
            replay(world, plan)
            t_replay.append(time.perf_counter() - t0)
            x, y, _ = world.pose()
            max_diff = max(max_diff, abs(x - r.end_pose[0]), abs(y - r.end_pose[1]))
    # Untimed: how many contacts each loop has to solve (walking vs standing robot).
    contacts_walk = statistics.fmean(mean_contacts(world, plan, n) for plan in plans)
    contacts_stand = mean_contacts(world, None, n)
    world.close()
    roll, bare, rep = (1e3 * statistics.median(t) for t in (t_roll, t_bare, t_replay))
    out = {
        "timestep": s.timestep,
        "solver_iterations": s.solver_iterations,
        "steps_per_rollout": n,
        "policies": len(params),
        "repeats": args.repeats,
        "samples": len(t_roll),
        "ms_rollout": roll,
        "ms_bare": bare,
        "ms_replay": rep,
        "ratio_vs_bare": roll / bare,
        "ratio_vs_replay": roll / rep,
        "ratio_replay_vs_bare": rep / bare,
        "paired_ratio_vs_bare_median": statistics.median(
            a / b for a, b in zip(t_roll, t_bare, strict=True)
        ),
        "paired_ratio_vs_replay_median": statistics.median(
            a / b for a, b in zip(t_roll, t_replay, strict=True)
        ),
        "replay_max_abs_diff_xy": max_diff,
        "mean_contact_points_rollout": contacts_walk,
        "mean_contact_points_bare": contacts_stand,
        "target_ratio": TARGET_OVERHEAD,
        "meets_target_vs_bare": roll / bare <= TARGET_OVERHEAD,
        "meets_target_vs_replay": roll / rep <= TARGET_OVERHEAD,
    }
    print(
        f"  rollout {roll:.1f} ms, bare {bare:.1f} ms, replay {rep:.1f} ms "
        f"(replay reproduces the rollout to {max_diff:.1e} m); contact points per step: "
        f"walking {contacts_walk:.1f}, standing {contacts_stand:.1f}",
        flush=True,
    )
    return out


# --- (3) parallel speedup ----------------------------------------------------------------------
def bench_parallel(args, params: np.ndarray) -> dict:
    spec, s = ConditionSpec(), BASE
    half = len(params) // 2  # rollouts per process; each = reset + n_steps bare steps
    ctx = mp.get_context("spawn")
    procs, conns = [], []
    for _ in range(2):
        parent, child = ctx.Pipe()
        p = ctx.Process(target=bare_worker, args=(child, s, params[0]), daemon=True)
        p.start()
        procs.append(p)
        conns.append(parent)
    for c in conns:
        assert c.recv() == "ready"
    # Warm: the pool's workers and this process's world for these settings.
    evaluate_batch(params, spec, s, workers=2)
    evaluate_batch(params[:8], spec, s, workers=1)

    t1s, t2s, c1s, c2s = [], [], [], []
    try:
        for rep in range(args.repeats):
            t0 = time.perf_counter()
            r1 = evaluate_batch(params, spec, s, workers=1)
            t1s.append(time.perf_counter() - t0)

            t0 = time.perf_counter()
            r2 = evaluate_batch(params, spec, s, workers=2)
            t2s.append(time.perf_counter() - t0)
            assert np.array_equal(r1.outcomes, r2.outcomes, equal_nan=True)

            t0 = time.perf_counter()
            conns[rep % 2].send(("run", n_steps(s), 2 * half))
            conns[rep % 2].recv()
            c1s.append(time.perf_counter() - t0)

            t0 = time.perf_counter()
            for c in conns:
                c.send(("run", n_steps(s), half))
            for c in conns:
                c.recv()
            c2s.append(time.perf_counter() - t0)
            print(
                f"  repeat {rep + 1}: workers=1 {t1s[-1]:.2f} s, workers=2 {t2s[-1]:.2f} s "
                f"(x{t1s[-1] / t2s[-1]:.2f}); bare serial {c1s[-1]:.2f} s, parallel "
                f"{c2s[-1]:.2f} s (x{c1s[-1] / c2s[-1]:.2f})",
                flush=True,
            )
    finally:
        for c in conns:
            c.send(("stop",))
        for p in procs:
            p.join(timeout=30)
    t1, t2, c1, c2 = (statistics.median(x) for x in (t1s, t2s, c1s, c2s))
    speedup, ceiling = t1 / t2, c1 / c2
    return {
        "batch": len(params),
        "repeats": args.repeats,
        "bare_runs_per_half": half,
        "bare_steps_per_half": half * n_steps(s),
        "s_workers1": t1,
        "s_workers2": t2,
        "speedup": speedup,
        "s_bare_serial": c1,
        "s_bare_parallel": c2,
        "ceiling_speedup": ceiling,
        "efficiency": speedup / ceiling,
        "efficiency_per_repeat_median": statistics.median(
            (a / b) / (c / d) for a, b, c, d in zip(t1s, t2s, c1s, c2s, strict=True)
        ),
        "all_s_workers1": t1s,
        "all_s_workers2": t2s,
        "all_s_bare_serial": c1s,
        "all_s_bare_parallel": c2s,
        "target_efficiency": TARGET_EFFICIENCY,
        "meets_target": speedup / ceiling >= TARGET_EFFICIENCY,
        "min_conclusive_ceiling": MIN_CONCLUSIVE_CEILING,
        "conclusive": ceiling >= MIN_CONCLUSIVE_CEILING,
    }


# --- main --------------------------------------------------------------------------------------
def print_selection(sel: dict) -> None:
    print()
    print(
        f"(1) timestep selection: {sel['policies']} random policies, intact, from reset; "
        f"reference {sel['reference']}"
    )
    print_table(
        [
            "setting",
            "steps",
            "ms/rollout",
            "speed",
            "r(dx)",
            "r(dy)",
            "r(dyaw)",
            "rmse dx mm",
            "rmse dy mm",
            "flip",
            "valid",
        ],
        [
            [
                r["name"],
                str(r["steps_per_rollout"]),
                fmt(r["ms_per_rollout"], ".1f"),
                fmt(r["speedup_vs_reference"], ".2f") + "x",
                fmt(r["corr_dx"], ".4f"),
                fmt(r["corr_dy"], ".4f"),
                fmt(r["corr_dyaw"], ".4f"),
                fmt(1e3 * r["rmse_dx"] if r["rmse_dx"] is not None else None, ".1f"),
                fmt(1e3 * r["rmse_dy"] if r["rmse_dy"] is not None else None, ".1f"),
                fmt(r["flip_rate"], ".1%"),
                str(r["n_valid_both"]),
            ]
            for r in sel["rows"]
        ],
    )
    print(
        f"signal across policies (reference): std dx {sel['reference_std_dx']:.3f} m, "
        f"std dy {sel['reference_std_dy']:.3f} m, std dyaw {sel['reference_std_dyaw']:.3f} rad"
    )
    c = sel["ceiling"]
    print(
        f"ceiling (reference vs itself, start +1 mm in x): r(dx) {fmt(c['corr_dx'], '.4f')}, "
        f"r(dy) {fmt(c['corr_dy'], '.4f')}, r(dyaw) {fmt(c['corr_dyaw'], '.4f')}"
    )
    meets = sel["candidates_meeting_target"]
    print(
        f"candidates with r(dx) and r(dy) >= {TARGET_CORRELATION}: "
        + (
            ", ".join(meets) + f"; fastest: {sel['fastest_candidate_meeting_target']}"
            if meets
            else "none"
        )
    )


def print_overhead(ovh: dict) -> None:
    print()
    print(
        f"(2) overhead at the model's settings (dt=1/{round(1 / ovh['timestep'])}, "
        f"it={ovh['solver_iterations']}, {ovh['steps_per_rollout']} steps), median of "
        f"{ovh['samples']} runs"
    )
    print_table(
        ["loop", "ms", "rollout / loop", f"target <= {TARGET_OVERHEAD}"],
        [
            ["rollout_from_reset", fmt(ovh["ms_rollout"], ".1f"), "1.00", ""],
            [
                "bare stepSimulation (standing)",
                fmt(ovh["ms_bare"], ".1f"),
                fmt(ovh["ratio_vs_bare"], ".3f"),
                "yes" if ovh["meets_target_vs_bare"] else "NO",
            ],
            [
                "replay (step + motor call/tick)",
                fmt(ovh["ms_replay"], ".1f"),
                fmt(ovh["ratio_vs_replay"], ".3f"),
                "yes" if ovh["meets_target_vs_replay"] else "NO",
            ],
        ],
    )

    print(
        f"contact points per step: rollouts {ovh['mean_contact_points_rollout']:.1f}, "
        f"bare (standing) {ovh['mean_contact_points_bare']:.1f}"
    )


def print_parallel(par: dict) -> None:
    print()
    print(f"(3) parallel: batch of {par['batch']}, median of {par['repeats']} repeats")
    print_table(
        ["measure", "1 proc s", "2 procs s", "speedup"],
        [
            [
                "evaluate_batch workers 1 vs 2",
                fmt(par["s_workers1"], ".2f"),
                fmt(par["s_workers2"], ".2f"),
                fmt(par["speedup"], ".2f") + "x",
            ],
            [
                "ceiling: bare physics, 2 processes",
                fmt(par["s_bare_serial"], ".2f"),
                fmt(par["s_bare_parallel"], ".2f"),
                fmt(par["ceiling_speedup"], ".2f") + "x",
            ],
        ],
    )
    print(
        f"speedup / ceiling = {par['efficiency']:.3f} (target >= {TARGET_EFFICIENCY}): "
        + ("OK" if par["meets_target"] else "BELOW TARGET")
        + (
            ""
            if par["conclusive"]
            else f" -- INCONCLUSIVE: the ceiling is {par['ceiling_speedup']:.2f}x < "
            f"{MIN_CONCLUSIVE_CEILING}x, no spare core was free (other load on the machine)"
        )
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=None, help="default benchmarks/results/sim.json")
    ap.add_argument("--policies", type=int, default=200, help="policies for timestep selection")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--overhead-policies", type=int, default=30)
    ap.add_argument("--batch", type=int, default=64, help="policies per batch in (3)")
    ap.add_argument(
        "--time-policies", type=int, default=0, help="policies timed serially in (1); 0 = all"
    )
    ap.add_argument(
        "--quick", action="store_true", help="tiny run (writes to the temp dir unless --out)"
    )
    ap.add_argument(
        "--anchor",
        nargs="*",
        default=None,
        metavar="GROUP",
        help=f"the legacy robot with the anchor's options: all (the default robot), or some of {list(ANCHOR_OPTIONS)}",
    )
    ap.add_argument(
        "--legacy", action="store_true", help="the legacy robot (before the anchor's model)"
    )
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE")
    ap.add_argument("--parts", default="1,2,3", help="which parts to run, e.g. 1 or 1,2")
    ap.add_argument("--workers", type=int, default=2, help="pool size for (1)'s outcomes")
    args = ap.parse_args(argv)
    global BASE
    BASE = base_settings(args.anchor, args.set, args.legacy)
    parts = {int(p) for p in args.parts.split(",")}
    if args.quick:
        args.policies, args.repeats = min(args.policies, 16), 1
        args.overhead_policies, args.batch = min(args.overhead_policies, 4), min(args.batch, 8)
    if args.out is None:
        args.out = (
            Path(tempfile.gettempdir()) / "clusterte-sim-quick.json"
            if args.quick
            else Path("benchmarks/results/sim.json")
        )

    info = machine_info()
    t_start = time.perf_counter()
    try:
        print(f"model: {BASE}", flush=True)
        sel = ovh = par = None
        if 1 in parts:
            print(f"(1) timestep selection: {args.policies} policies", flush=True)
            sel = bench_selection(args, np.random.default_rng(0).random((args.policies, 36)))
        if 2 in parts:
            print(f"(2) overhead: {args.overhead_policies} policies x {args.repeats}", flush=True)
            ovh = bench_overhead(
                args, np.random.default_rng(2).random((args.overhead_policies, 36))
            )
        if 3 in parts:
            print(
                f"(3) parallel: batch of {args.batch}, {args.repeats} repeats (ceiling: 2 x {args.batch // 2} bare runs)",
                flush=True,
            )
            par = bench_parallel(args, np.random.default_rng(1).random((args.batch, 36)))
    finally:
        shutdown_pools()
    if hasattr(os, "getloadavg"):
        info["loadavg_end"] = list(os.getloadavg())
    info["total_seconds"] = time.perf_counter() - t_start

    if sel:
        print_selection(sel)
    if ovh:
        print_overhead(ovh)
    if par:
        print_parallel(par)
    print(
        f"machine: {info['cpu_count']} CPUs, {info['platform']}, python {info['python']}, "
        f"pybullet {info['pybullet']}, load avg {info.get('loadavg_start', ['?'])[0]:.2f} -> "
        f"{info.get('loadavg_end', ['?'])[0]:.2f}; total {info['total_seconds']:.0f} s"
    )

    result = {
        "benchmark": "sim",
        "quick": args.quick,
        "settings": vars(args) | {"out": str(args.out)},
        "machine": info,
        "model": dataclasses.asdict(BASE),
        "timestep_selection": sel,
        "overhead": ovh,
        "parallel": par,
    }
    write_json_atomic(args.out, jsonable(result), allow_nan=False)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
