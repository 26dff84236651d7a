"""Compare our pybullet pexod with the anchor's: APROL's shipped MAP-Elites elites, re-run here.

The anchor (Kaushik et al. 2019, resibots/kaushik_2019_aprol, pybullet) ships MAP-Elites archives
of the same pexod hexapod and 36-parameter controller; each row is (fitness, descriptor x,
descriptor y, 36 parameters), the descriptor being the final body position after 1 s of zero
parameters then 3 s of policy: xy = (2 d - 1) * 1.5 m (world frame, from a start at the origin).
An archive's directory names its condition: ``hexapod_map_block_<legs|None>_friction_<f>`` (ground
lateral friction f; the blocked legs' parameters are zeroed, so they hold the neutral pose).

(1) Agreement with the anchor. Every elite of every archive, from a reset at the origin, at our
    settings (physics: ``--timestep``, ``--iterations``, default 1/240 s and 30, our defaults):
    legacy (``SimSettings.legacy()``), the anchor's options all on (``SimSettings.anchor()``, the default),
    each switched on alone, each left out of the full set, and the full set at the anchor's own
    physics (dt 1/250 s, 50 solver iterations, g = 10). Measured as the anchor measures: the
    final body xy in the world frame. Per setting and archive: r(x), r(y) (Pearson, over elites
    that did not flip here), rms and median of the xy error, reach (median / 95th percentile /
    max of |xy|, ours vs the anchor's) and the flip rate (the anchor's elites never flipped there:
    it discarded flipping policies). The *ceiling* is the full set against itself from a start
    moved 1 mm in x: contact chaos bounds any agreement.
(2) Flip rates per condition, legacy vs anchor options: ``--random`` random policies
    (``default_rng(0)``), the anchor's intact elites, and optionally our repertoire's elites
    (``--repertoire``), each under the intact robot and every entry of
    configs/conditions/evaluation.yaml (unjittered).
(3) Reach and condition magnitudes, legacy vs anchor options: reach (|dx|, |dy|, |(dx, dy)|
    percentiles) of ``--sweep-random`` random policies and of the anchor's intact elites, and per
    motor_strength / ground friction value the flip rate, median displacement and the rms change
    of (dx, dy) from the intact outcomes (relative to the intact rms displacement).
(4) The velocity servo's implementation: ours (pybullet's position motor with kp = gain dt and
    its velocity clamp) vs the anchor's code path (velocity motors set before every step), and
    vs ours from a start moved 1 mm, on the intact elites.

    python benchmarks/anchor.py [--archives tests/data/anchor] [--per-archive 0] [--random 50] \
        [--condition-elites 40] [--repertoire PATH] [--sweep-random 30] [--parts 1,2,3,4] \
        [--workers 1] [--out benchmarks/results/anchor.json]

The default archives are the small fixture tests/data/anchor/ (100 elites, README there). The
anchor's full archives: ``git --git-dir=<mirror> archive HEAD data/hexapod_prior | tar -x -C DIR``
then ``--archives DIR/data/hexapod_prior --per-archive 80`` (``--select REGEX`` for some). ``--write-fixture DIR`` regenerates
the fixture from the full archives.
"""

from __future__ import annotations

import argparse
import math
import re
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pybullet as pb

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from _results import jsonable, write_json_atomic  # noqa: E402

from clusterte.sim.conditions import ConditionSpec, load_distribution  # noqa: E402
from clusterte.sim.controller import N_SAMPLES  # noqa: E402
from clusterte.sim.evaluator import _world_for, process_pool, shutdown_pools  # noqa: E402
from clusterte.sim.world import ANCHOR_OPTIONS, HexapodWorld, SimSettings  # noqa: E402

FIXTURE = ROOT / "tests/data/anchor"
ANCHOR_REPO = "resibots/kaushik_2019_aprol"
ANCHOR_COMMIT = "d1adb40af6e91d264ceab2d7f48a0852bc7a27f6"
DESCRIPTOR_SCALE = 1.5  # the anchor's max_dispalcement: xy = (2 d - 1) * 1.5
CEILING_POSE = (0.001, 0.0, 0.0)
# Archives in the fixture and how many elites of each (seeded choice over the pooled maps).
FIXTURE_ARCHIVES = {
    "hexapod_map_block_None_friction_1": 40,
    "hexapod_map_block_None_friction_0.6": 15,
    "hexapod_map_block_None_friction_5": 15,
    "hexapod_map_block_1_friction_1": 15,
    "hexapod_map_block_0_3_friction_1": 15,
}
_NAME = re.compile(r"block_(None|\d+(?:_\d+)*)_friction_([0-9.]+)")


# --- reading the anchor's archives ----------------------------------------------------------
@dataclass
class Archive:
    name: str  # e.g. "block_None_friction_1"
    spec: ConditionSpec
    params: np.ndarray  # (n, 36)
    xy: np.ndarray  # (n, 2) the anchor's final body position
    source: list[str]  # per elite: "archive_map<k>_5000.dat row <i>"


def condition_of(name: str) -> ConditionSpec:
    m = _NAME.search(name)
    if not m:
        raise ValueError(f"{name}: not an archive name of the form block_<legs|None>_friction_<f>")
    legs = () if m.group(1) == "None" else tuple(int(v) for v in m.group(1).split("_"))
    short = f"block_{m.group(1)}_friction_{m.group(2)}"
    return ConditionSpec(name=short, blocked_legs=legs, friction=float(m.group(2)))


def _rows(path: Path) -> np.ndarray:
    data = np.loadtxt(path, comments="#", ndmin=2)
    if data.shape[1] != 39:
        raise ValueError(
            f"{path}: expected 39 columns (fitness, 2 descriptors, 36), got {data.shape}"
        )
    return data


def _archive(name: str, data: np.ndarray, source: list[str]) -> Archive:
    spec = condition_of(name)
    return Archive(
        spec.name, spec, data[:, 3:39], (2 * data[:, 1:3] - 1) * DESCRIPTOR_SCALE, source
    )


def load_archives(
    path: Path, per_archive: int = 0, seed: int = 0, select: str | None = None
) -> list[Archive]:
    """The fixture (``block_*.dat`` files) or the anchor's tree (``hexapod_map_block_*/`` dirs).

    From the anchor's tree the three maps of an archive are pooled and ``per_archive`` elites
    drawn with ``default_rng(seed)`` (0 = all); the fixture is used whole.
    """
    path = Path(path)
    files = sorted(path.glob("block_*.dat"))
    if files:
        out = []
        for f in files:
            src = [line.split("#", 1)[1].strip() for line in f.read_text().splitlines()
                   if line.strip() and not line.startswith("#")]  # fmt: skip
            out.append(_archive(f.stem, _rows(f), src))
        return [a for a in out if not select or re.search(select, a.name)]
    dirs = sorted(d for d in path.glob("hexapod_map_block_*") if d.is_dir())
    if not dirs:
        raise SystemExit(f"{path}: no block_*.dat files and no hexapod_map_block_* directories")
    if select:
        dirs = [d for d in dirs if re.search(select, condition_of(d.name).name)]
    return [_load_dir(d, per_archive, seed) for d in dirs]


def _load_dir(d: Path, n: int, seed: int = 0) -> Archive:
    """One archive directory of the anchor's tree: its maps pooled, ``n`` elites drawn (0 = all)."""
    parts, src = [], []
    for f in sorted(d.glob("archive_map*_5000.dat")):
        rows = _rows(f)
        parts.append(rows)
        src += [f"{f.name} row {i}" for i in range(len(rows))]
    if not parts:
        raise SystemExit(f"{d}: no archive_map*_5000.dat")
    data = np.concatenate(parts)
    if n and n < len(data):
        pick = np.sort(np.random.default_rng(seed).choice(len(data), n, replace=False))
        data, src = data[pick], [src[i] for i in pick]
    return _archive(d.name, data, src)


def write_fixture(archives_root: Path, out_dir: Path) -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    for name, n in FIXTURE_ARCHIVES.items():
        d = archives_root / name
        a = _load_dir(d, n)
        lines = [
            f"# {n} elites of {ANCHOR_REPO}@{ANCHOR_COMMIT}",
            f"# data/hexapod_prior/{name}/archive_map{{0,1,2}}_5000.dat, rows verbatim, chosen by",
            "# benchmarks/anchor.py --write-fixture (default_rng(0) over the pooled maps).",
            "# columns: fitness, descriptor x, descriptor y (xy = (2 d - 1) * 1.5 m), 36 parameters",
        ]
        texts = {f.name: f.read_text().splitlines() for f in d.glob("archive_map*_5000.dat")}
        for src in a.source:
            fname, _, row = src.partition(" row ")
            lines.append(f"{texts[fname][int(row)].strip()}  # {src}")
        (out_dir / f"{a.name}.dat").write_text("\n".join(lines) + "\n")
        print(f"wrote {out_dir / (a.name + '.dat')} ({len(a.source)} elites)")


# --- rollouts --------------------------------------------------------------------------------
def rollout_chunk(spec_json: str, settings: SimSettings, params: np.ndarray, pose) -> np.ndarray:
    """Rows (dx, dy, dyaw, end x, end y, end yaw, flipped, body contact, nonfinite) from ``pose``."""
    world = _world_for(ConditionSpec.model_validate_json(spec_json), settings)
    out = []
    for p in np.asarray(params, dtype=float):
        r = world.rollout_from_reset(p, pose)
        out.append((r.dx, r.dy, r.dyaw, *r.end_pose, r.flipped, r.body_contact, r.nonfinite))
    return np.array(out, dtype=float).reshape(-1, 9)


def run(params, spec: ConditionSpec, settings: SimSettings, workers: int, pose=(0.0, 0.0, 0.0)):
    params = np.asarray(params, dtype=float)
    chunks = [params[i : i + 8] for i in range(0, len(params), 8)]
    js = spec.model_dump_json()
    if workers <= 1:
        parts = [rollout_chunk(js, settings, c, pose) for c in chunks]
    else:
        pool = process_pool(workers)
        parts = [
            f.result() for f in [pool.submit(rollout_chunk, js, settings, c, pose) for c in chunks]
        ]
    return np.concatenate(parts) if parts else np.zeros((0, 9))


def settings_rows(base: SimSettings) -> dict[str, SimSettings]:
    groups = list(ANCHOR_OPTIONS)
    rows = {"legacy": base, "anchor (all five)": SimSettings.anchor(**_physics(base))}
    for g in groups:
        rows[f"only {g}"] = SimSettings.anchor(g, **_physics(base))
    for g in groups:
        rows[f"all but {g}"] = SimSettings.anchor(*[h for h in groups if h != g], **_physics(base))
    rows["anchor, its physics"] = SimSettings.anchor(
        timestep=0.004, solver_iterations=50, gravity=10.0
    )
    return rows


def _physics(s: SimSettings) -> dict:
    return {"timestep": s.timestep, "solver_iterations": s.solver_iterations}


# --- metrics ---------------------------------------------------------------------------------
def pearson(a: np.ndarray, b: np.ndarray) -> float | None:
    if len(a) < 3 or np.std(a) == 0 or np.std(b) == 0:
        return None
    return float(np.corrcoef(a, b)[0, 1])


def compare(ours_xy: np.ndarray, ref_xy: np.ndarray, flipped: np.ndarray) -> dict:
    ok = ~flipped & np.all(np.isfinite(ours_xy), axis=1)
    err = np.linalg.norm(ours_xy[ok] - ref_xy[ok], axis=1)
    reach, ref_reach = np.linalg.norm(ours_xy[ok], axis=1), np.linalg.norm(ref_xy, axis=1)

    def q(v, p):
        return float(np.percentile(v, p)) if len(v) else None

    return {
        "n": int(len(ref_xy)),
        "n_valid": int(ok.sum()),
        "r_x": pearson(ours_xy[ok, 0], ref_xy[ok, 0]),
        "r_y": pearson(ours_xy[ok, 1], ref_xy[ok, 1]),
        "rms": float(np.sqrt(np.mean(err**2))) if len(err) else None,
        "median_error": q(err, 50),
        "p90_error": q(err, 90),
        "max_error": float(err.max()) if len(err) else None,
        "reach_median": q(reach, 50),
        "reach_p95": q(reach, 95),
        "reach_max": float(reach.max()) if len(reach) else None,
        "anchor_reach_median": q(ref_reach, 50),
        "anchor_reach_p95": q(ref_reach, 95),
        "anchor_reach_max": float(ref_reach.max()),
        "flip_rate": float(flipped.mean()),
    }


def bench_agreement(args, archives: list[Archive]) -> dict:
    rows = settings_rows(
        SimSettings.legacy(timestep=args.timestep, solver_iterations=args.iterations)
    )
    out: dict = {"settings": {k: vars(v) for k, v in rows.items()}, "rows": {}, "per_elite": {}}
    runs: dict[str, dict[str, np.ndarray]] = {}
    for name, s in rows.items():
        t0 = time.perf_counter()
        runs[name] = {a.name: run(a.params, a.spec, s, args.workers) for a in archives}
        print(f"  {name:<24} {time.perf_counter() - t0:6.1f} s", flush=True)
    t0 = time.perf_counter()
    anchor_s = rows["anchor (all five)"]
    ceiling = {
        a.name: run(a.params, a.spec, anchor_s, args.workers, CEILING_POSE) for a in archives
    }
    print(f"  {'ceiling (1 mm)':<24} {time.perf_counter() - t0:6.1f} s", flush=True)
    for name, per in runs.items():
        res = {}
        for a in archives:
            r = per[a.name]
            res[a.name] = compare(r[:, 3:5], a.xy, r[:, 6] > 0)
            res[a.name]["body_contact_rate"] = float((r[:, 7] > 0).mean())
            # Policy-start frame outcome vs the world-frame end: the settle's drift.
            res[a.name]["mean_abs_outcome_minus_world_xy"] = float(
                np.nanmean(np.linalg.norm(r[:, :2] - r[:, 3:5], axis=1))
            )
        allr = np.concatenate([per[a.name] for a in archives])
        res["all"] = compare(allr[:, 3:5], np.concatenate([a.xy for a in archives]), allr[:, 6] > 0)
        out["rows"][name] = res
    res = {}
    for a in archives:
        # The ceiling's reference is our own anchor run, moved 1 mm (x shifted back).
        ref = runs["anchor (all five)"][a.name]
        moved = ceiling[a.name][:, 3:5] - np.array(CEILING_POSE[:2])
        res[a.name] = compare(moved, ref[:, 3:5], (ceiling[a.name][:, 6] > 0) | (ref[:, 6] > 0))
    allc = np.concatenate([ceiling[a.name] for a in archives])
    allr = np.concatenate([runs["anchor (all five)"][a.name] for a in archives])
    res["all"] = compare(
        allc[:, 3:5] - np.array(CEILING_POSE[:2]), allr[:, 3:5], (allc[:, 6] > 0) | (allr[:, 6] > 0)
    )
    out["rows"]["ceiling: anchor vs itself +1 mm"] = res
    for name in ("legacy", "anchor (all five)"):
        out["per_elite"][name] = {
            a.name: {
                "source": a.source,
                "error": np.linalg.norm(runs[name][a.name][:, 3:5] - a.xy, axis=1),
                "flipped": runs[name][a.name][:, 6] > 0,
                "anchor_xy": a.xy,
                "ours_xy": runs[name][a.name][:, 3:5],
            }
            for a in archives
        }
    return out


def bench_flips(args, archives: list[Archive]) -> dict:
    dist = load_distribution(ROOT / "configs/conditions/evaluation.yaml")
    specs = [ConditionSpec()] + [c.spec for c in dist.conditions]
    groups = {"random": np.random.default_rng(0).random((args.random, 36))}
    intact = [a for a in archives if a.spec.blocked_legs == () and a.spec.friction == 1.0]
    if intact and args.condition_elites:
        groups["anchor_elites"] = intact[0].params[: args.condition_elites]
    if args.repertoire:
        import pandas as pd

        rep = pd.read_parquet(args.repertoire)
        p = rep[[f"p{i:02d}" for i in range(36)]].to_numpy()
        pick = np.random.default_rng(0).permutation(len(p))[: args.condition_elites or len(p)]
        groups["repertoire_elites"] = p[np.sort(pick)]
    settings = {"legacy": SimSettings.legacy(), "anchor": SimSettings.anchor()}
    out: dict = {"conditions": [s.name for s in specs], "groups": {}}
    for gname, params in groups.items():
        if not len(params):
            continue
        t0 = time.perf_counter()
        table = {}
        for spec in specs:
            row = {}
            for sname, s in settings.items():
                r = run(params, spec, s, args.workers)
                disp = np.linalg.norm(r[~(r[:, 6] > 0), :2], axis=1)
                row[sname] = {
                    "flip_rate": float((r[:, 6] > 0).mean()),
                    "body_contact_rate": float((r[:, 7] > 0).mean()),
                    "median_displacement": float(np.median(disp)) if len(disp) else None,
                    "p95_displacement": float(np.percentile(disp, 95)) if len(disp) else None,
                }
            table[spec.name] = row
        out["groups"][gname] = {"n": int(len(params)), "by_condition": table}
        print(f"  flips, {gname} ({len(params)}): {time.perf_counter() - t0:.1f} s", flush=True)
    return out


class AnchorCodePathWorld(HexapodWorld):
    """Our world, but the velocity servo the anchor's way: before every physics step, read the
    joint positions and set pybullet's velocity motors to clip(gain * error, +/- max)."""

    def _drive(self, ptable, n, step0, flags, on_step=None) -> None:
        c, s, robot = self.client, self.settings, self._robot
        powered = [j for j, on in zip(self._joints, self._powered, strict=True) if on]
        forces = list(self._forces[self._powered])
        hold = np.zeros(len(powered))
        for k in range(n):
            col = int(k * s.timestep * N_SAMPLES) % N_SAMPLES if ptable is not None else -2
            if powered:
                target = ptable[:, col] if col >= 0 else hold
                now = np.array(
                    [st[0] for st in pb.getJointStates(robot, powered, physicsClientId=c)]
                )
                v = np.clip(
                    (target - now) * s.servo_gain, -s.servo_max_velocity, s.servo_max_velocity
                )
                pb.setJointMotorControlArray(robot, powered, pb.VELOCITY_CONTROL,
                    targetVelocities=v, forces=forces, physicsClientId=c)  # fmt: skip
            pb.stepSimulation(physicsClientId=c)
            if (step0 + k) % s.check_every == 0 and self._up_z() < 0.0:
                flags.flipped = True


def bench_servo_code_path(args, archives: list[Archive]) -> dict:
    """Our velocity servo (pybullet's position motor with its velocity clamp) vs the anchor's
    code path (velocity motors set every step), on the intact elites, serially, timed."""
    intact = [a for a in archives if a.spec.blocked_legs == () and a.spec.friction == 1.0]
    if not intact:
        return {}
    a, s = intact[0], SimSettings.anchor()
    out = {}
    for name, cls, pose in (
        ("ours", HexapodWorld, (0.0, 0.0, 0.0)),
        ("ours +1 mm", HexapodWorld, CEILING_POSE),
        ("anchor's code path", AnchorCodePathWorld, (0.0, 0.0, 0.0)),
    ):
        with cls(a.spec, s) as world:
            world.rollout_from_reset(a.params[0])
            t0 = time.perf_counter()
            xy = np.array([world.rollout_from_reset(p, pose).end_pose[:2] for p in a.params])
            ms = 1e3 * (time.perf_counter() - t0) / len(a.params)
        out[name] = {"xy": xy - np.array(pose[:2]), "ms_per_rollout": ms}
    res = {"archive": a.name, "n": len(a.params)}
    for name in ("ours +1 mm", "anchor's code path"):
        e = np.linalg.norm(out[name]["xy"] - out["ours"]["xy"], axis=1)
        vs_anchor = np.linalg.norm(out[name]["xy"] - a.xy, axis=1)
        res[name] = {
            "rms_vs_ours": float(np.sqrt(np.mean(e**2))),
            "median_vs_ours": float(np.median(e)),
            "max_vs_ours": float(e.max()),
            "rms_vs_anchor": float(np.sqrt(np.mean(vs_anchor**2))),
            "ms_per_rollout": out[name]["ms_per_rollout"],
        }
    e = np.linalg.norm(out["ours"]["xy"] - a.xy, axis=1)
    res["ours"] = {
        "rms_vs_anchor": float(np.sqrt(np.mean(e**2))),
        "ms_per_rollout": out["ours"]["ms_per_rollout"],
    }
    print(f"  servo code path ({len(a.params)} elites): done", flush=True)
    return res


MOTOR_STRENGTHS = (0.03, 0.05, 0.1, 0.2, 0.3, 0.5, 0.7, 1.0)
FRICTIONS = (0.05, 0.1, 0.2, 0.3, 0.5, 0.7, 1.0, 2.0)


def _spread(v: np.ndarray) -> dict:
    v = np.abs(v[np.isfinite(v)])
    if not len(v):
        return {}
    return {f"p{q}": float(np.percentile(v, q)) for q in (50, 90, 95, 99)} | {"max": float(v.max())}


def bench_magnitudes(args, archives: list[Archive]) -> dict:
    """Reach (for descriptor bounds) and what motor_strength / friction change, legacy vs anchor.

    Per value: flip rate, median displacement, and how far the outcomes move from the intact
    ones (rms of the (dx, dy) change over policies valid in both, and that over the intact
    outcomes' rms displacement: 0 = no effect, ~1 = as large as walking itself).
    """
    groups = {"random": np.random.default_rng(0).random((args.sweep_random, 36))}
    intact = [a for a in archives if a.spec.blocked_legs == () and a.spec.friction == 1.0]
    if intact:
        groups["anchor_elites"] = intact[0].params
    settings = {"legacy": SimSettings.legacy(), "anchor": SimSettings.anchor()}
    out: dict = {"motor_strength": list(MOTOR_STRENGTHS), "friction": list(FRICTIONS)}
    for gname, params in groups.items():
        t0 = time.perf_counter()
        g: dict = {"n": int(len(params))}
        for sname, s in settings.items():
            base = run(params, ConditionSpec(), s, args.workers)
            ok0 = base[:, 6] == 0
            scale = float(np.sqrt(np.mean(np.sum(base[ok0, :2] ** 2, axis=1))))
            res: dict = {
                "reach_dx": _spread(base[ok0, 0]),
                "reach_dy": _spread(base[ok0, 1]),
                "reach": _spread(np.linalg.norm(base[ok0, :2], axis=1)),
                "intact_flip_rate": float((~ok0).mean()),
            }
            for field, values in (("motor_strength", MOTOR_STRENGTHS), ("friction", FRICTIONS)):
                rows = []
                for v in values:
                    r = run(
                        params, ConditionSpec(name=f"{field}_{v}", **{field: v}), s, args.workers
                    )
                    ok = ok0 & (r[:, 6] == 0)
                    change = np.sqrt(np.mean(np.sum((r[ok, :2] - base[ok, :2]) ** 2, axis=1)))
                    disp = np.linalg.norm(r[r[:, 6] == 0, :2], axis=1)
                    rows.append({
                        "value": v,
                        "flip_rate": float((r[:, 6] > 0).mean()),
                        "median_displacement": float(np.median(disp)) if len(disp) else None,
                        "rms_change_from_intact": float(change),
                        "relative_change": float(change / scale) if scale > 0 else None,
                    })  # fmt: skip
                res[field] = rows
            g[sname] = res
        out[gname] = g
        print(
            f"  magnitudes, {gname} ({len(params)}): {time.perf_counter() - t0:.1f} s", flush=True
        )
    return out


# --- printing --------------------------------------------------------------------------------
def fmt(x, spec: str) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "n/a"
    return format(x, spec)


def print_table(headers: list[str], rows: list[list[str]]) -> None:
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(headers)]
    print(
        "  ".join(
            h.rjust(w) if i else h.ljust(w)
            for i, (h, w) in enumerate(zip(headers, widths, strict=True))
        )
    )
    print("-" * (sum(widths) + 2 * (len(widths) - 1)))
    for r in rows:
        print(
            "  ".join(
                c.rjust(w) if i else c.ljust(w)
                for i, (c, w) in enumerate(zip(r, widths, strict=True))
            )
        )


def print_agreement(agr: dict, archives: list[Archive]) -> None:
    main = next((a.name for a in archives if a.name == "block_None_friction_1"), archives[0].name)
    intact = main == "block_None_friction_1"
    keys = [(main, f"{main} (intact, the anchor's friction 1)" if intact else main)]
    if len(archives) > 1:
        keys.append(("all", "all archives"))
    for key, title in keys:
        n = agr["rows"]["legacy"][key]["n"]
        print(f"\n(1) agreement with the anchor's recorded outcomes: {title}, {n} elites")
        rows = []
        for name, res in agr["rows"].items():
            m = res[key]
            rows.append([
                name, fmt(m["r_x"], ".3f"), fmt(m["r_y"], ".3f"), fmt(m["rms"], ".3f"),
                fmt(m["median_error"], ".3f"), fmt(m["p90_error"], ".3f"),
                f"{fmt(m['reach_median'], '.2f')} / {fmt(m['anchor_reach_median'], '.2f')}",
                f"{fmt(m['reach_max'], '.2f')} / {fmt(m['anchor_reach_max'], '.2f')}",
                fmt(m["flip_rate"], ".1%"),
            ])  # fmt: skip
        print_table(
            [
                "setting",
                "r(x)",
                "r(y)",
                "rms m",
                "median m",
                "p90 m",
                "reach med",
                "reach max",
                "flip",
            ],
            rows,
        )
    print("\nper archive (anchor, all five): r(x) r(y) rms flip")
    for a in archives:
        m = agr["rows"]["anchor (all five)"][a.name]
        lm = agr["rows"]["legacy"][a.name]
        print(
            f"  {a.name:<28} anchor {fmt(m['r_x'], '.3f')} {fmt(m['r_y'], '.3f')} "
            f"{fmt(m['rms'], '.3f')} {fmt(m['flip_rate'], '.1%')}   legacy {fmt(lm['r_x'], '.3f')} "
            f"{fmt(lm['r_y'], '.3f')} {fmt(lm['rms'], '.3f')} {fmt(lm['flip_rate'], '.1%')}"
        )


def print_flips(fl: dict) -> None:
    for gname, g in fl["groups"].items():
        print(f"\n(2) flip rate per condition, {gname} ({g['n']}): legacy -> anchor "
              "(median displacement m)")  # fmt: skip
        rows = []
        for cname, row in g["by_condition"].items():
            lg, an = row["legacy"], row["anchor"]
            rows.append([
                cname, fmt(lg["flip_rate"], ".1%"), fmt(an["flip_rate"], ".1%"),
                fmt(lg["median_displacement"], ".2f"), fmt(an["median_displacement"], ".2f"),
            ])  # fmt: skip
        print_table(["condition", "flip legacy", "flip anchor", "disp legacy", "disp anchor"], rows)


def print_magnitudes(mg: dict) -> None:
    for gname in ("random", "anchor_elites"):
        if gname not in mg:
            continue
        g = mg[gname]
        print(f"\n(3) {gname} ({g['n']}): reach of |dx|, |dy|, |(dx, dy)| (p50 / p95 / max, m)")
        for sname in ("legacy", "anchor"):
            r = g[sname]
            print(
                f"  {sname:<7} "
                + "   ".join(
                    f"{k[6:] or 'xy'} {fmt(r[k].get('p50'), '.2f')} / {fmt(r[k].get('p95'), '.2f')}"
                    f" / {fmt(r[k].get('max'), '.2f')}"
                    for k in ("reach_dx", "reach_dy", "reach")
                )
                + f"   intact flips {fmt(r['intact_flip_rate'], '.1%')}"
            )
        for field in ("motor_strength", "friction"):
            print(f"  {field}: flip rate, median displacement, change from intact (relative)")
            rows = []
            for i, v in enumerate(mg[field]):
                lg, an = g["legacy"][field][i], g["anchor"][field][i]
                rows.append([
                    str(v),
                    fmt(lg["flip_rate"], ".0%"), fmt(lg["median_displacement"], ".2f"),
                    fmt(lg["relative_change"], ".2f"),
                    fmt(an["flip_rate"], ".0%"), fmt(an["median_displacement"], ".2f"),
                    fmt(an["relative_change"], ".2f"),
                ])  # fmt: skip
            print_table(
                [field, "flip L", "disp L", "change L", "flip A", "disp A", "change A"], rows
            )


def _fraction(text: str) -> float:
    num, _, den = text.partition("/")
    return float(num) / float(den) if den else float(num)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--archives", type=Path, default=FIXTURE)
    ap.add_argument("--per-archive", type=int, default=0, help="elites per anchor archive; 0 = all")
    ap.add_argument(
        "--select", default=None, help="regex on archive names, e.g. 'block_None_friction_1$'"
    )
    ap.add_argument("--random", type=int, default=50, help="random policies per condition in (2)")
    ap.add_argument("--condition-elites", type=int, default=40, help="elites per condition in (2)")
    ap.add_argument("--repertoire", type=Path, default=None, help="our repertoire.parquet for (2)")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument(
        "--timestep", type=_fraction, default=1 / 240, help="(1)'s physics step, e.g. 1/120"
    )
    ap.add_argument("--iterations", type=int, default=30, help="(1)'s solver iterations")
    ap.add_argument("--sweep-random", type=int, default=30, help="random policies in (3)")
    ap.add_argument(
        "--parts",
        default="1,2,3,4",
        help="which parts: 1 agreement, 2 flips, 3 magnitudes, 4 servo implementation",
    )
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks/results/anchor.json")
    ap.add_argument("--write-fixture", type=Path, default=None, help="write the fixture and exit")
    args = ap.parse_args(argv)
    if args.write_fixture:
        write_fixture(args.archives, args.write_fixture)
        return 0
    archives = load_archives(args.archives, args.per_archive, select=args.select)
    if not archives:
        raise SystemExit(f"{args.archives}: no archive matches --select {args.select}")
    parts = {int(p) for p in args.parts.split(",")}
    t_start = time.perf_counter()
    agr = fl = mg = sv = None
    try:
        if 1 in parts:
            n = sum(len(a.params) for a in archives)
            print(f"(1) agreement: {n} elites of {len(archives)} archives", flush=True)
            agr = bench_agreement(args, archives)
        if 2 in parts:
            print("(2) flip rates per condition", flush=True)
            fl = bench_flips(args, archives)
        if 3 in parts:
            print("(3) reach and condition magnitudes", flush=True)
            mg = bench_magnitudes(args, archives)
        if 4 in parts:
            print("(4) the velocity servo's implementation", flush=True)
            sv = bench_servo_code_path(args, archives)
    finally:
        shutdown_pools()
    if agr:
        print_agreement(agr, archives)
    if fl:
        print_flips(fl)
    if mg:
        print_magnitudes(mg)
    if sv:
        print(f"\n(4) velocity servo, {sv['archive']} ({sv['n']} elites), final xy vs ours:")
        for name in ("ours +1 mm", "anchor's code path"):
            m = sv[name]
            print(
                f"  {name:<20} rms {m['rms_vs_ours']:.4f} m, median {m['median_vs_ours']:.4f}, "
                f"max {m['max_vs_ours']:.3f}; vs the anchor rms {m['rms_vs_anchor']:.3f} m; "
                f"{m['ms_per_rollout']:.0f} ms/rollout"
            )
        print(
            f"  {'ours':<20} vs the anchor rms {sv['ours']['rms_vs_anchor']:.3f} m; "
            f"{sv['ours']['ms_per_rollout']:.0f} ms/rollout"
        )
    result = {
        "benchmark": "anchor",
        "anchor": {"repo": ANCHOR_REPO, "commit": ANCHOR_COMMIT},
        "args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
        "archives": {
            a.name: {"n": len(a.params), "spec": a.spec.model_dump(mode="json")} for a in archives
        },
        "agreement": agr,
        "flips": fl,
        "magnitudes": mg,
        "servo_code_path": sv,
        "total_seconds": time.perf_counter() - t_start,
    }
    write_json_atomic(args.out, jsonable(result), allow_nan=False)
    print(f"\nwrote {args.out} ({result['total_seconds']:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
