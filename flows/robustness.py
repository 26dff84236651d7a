"""The robustness study (issue #23): the pipeline over a family of drawn deployments, pooled.

Each draw (:func:`clusterte.robustness.draw_deployment`) is written as an experiment config of
its own (``outputs/robustness/<key>/draw-<k>/config.yaml`` with its ``conditions/world.yaml``)
and run by :func:`flows.pipeline.pipeline`: the design-time stages are the base config's
(cached), the fleet, re-clustering and evaluation the draw's. The draws' summaries are pooled
by random effects (:func:`clusterte.robustness.pool_draws`) into ``summary.json``,
``results.md`` and a forest plot per comparison.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import pandas as pd
import yaml
from prefect import flow

from clusterte import numerics, report
from clusterte.config import load_config, load_robustness_config
from clusterte.robustness import draw_config, draw_deployment, gap_closure, pool_draws
from clusterte.sim.conditions import read_yaml
from flows.pipeline import pipeline
from flows.provenance import git_commit
from flows.tracking import mlflow_run
from tasks.common import save_figure, write_json, write_parquet, write_text

#: The methods whose shortfall against the oracle is diagnosed per situation.
DIAGNOSED = ("proposed", "proposed_sub", "proposed_hybrid", "fleet_pooled")
#: Fleet robots per situation, binned for the pooled diagnostics table.
ROBOT_BINS = ((0, 0), (1, 3), (4, 6), (7, 10**6))


@dataclass(frozen=True)
class RobustnessArtifact:
    """The study's folder and its summary (``draws``, ``pooled``, ``provenance``)."""

    out_dir: Path
    summary: dict


def _study_key(config_path: Path, base_path: Path) -> str:
    h = hashlib.sha256()
    for path in (config_path, base_path):
        h.update(path.read_bytes())
    return h.hexdigest()[:16]


def write_draw(
    base_path: Path,
    base_data: dict,
    deployment,
    name: str,
    fleet: dict,
    evaluation: dict,
    out: Path,
) -> Path:
    """One draw's config, its world and a copy of the base's condition files, in ``out``
    (the same relative paths as beside the base: the design-time stages' keys stay the same)."""
    data = draw_config(base_data, deployment, name, fleet, evaluation)
    (out / "conditions").mkdir(parents=True, exist_ok=True)
    for relative in (
        (data.get("conditions") or {}).get("distribution"),
        (data.get("evaluation") or {}).get("novel"),
    ):
        if relative:
            target = out / relative
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(base_path.parent / relative, target)
    world = deployment.world.model_dump(mode="json", exclude_defaults=True)
    write_text(yaml.safe_dump(world, sort_keys=False), out / "conditions" / "world.yaml")
    write_text(yaml.safe_dump(data, sort_keys=False), out / "config.yaml")
    return out / "config.yaml"


def draw_entry(deployment, summary: dict, pairs, results_dir: Path) -> dict:
    """What the robustness summary keeps of one draw: its spec, reality gap (the intact
    robot's on-policy prediction error under the intact simulated prior, from the reference
    episodes), controls, tests and primary family on seen cases, and each method's gap closure."""
    seen = summary["methods"].get("seen", {})
    reference = summary["methods"].get("reference", {}).get("no_adapt", {})
    methods = sorted({a for a, _ in pairs} | {b for _, b in pairs})
    return {
        "spec": deployment.to_json(),
        "reality_gap": {"intact_prediction_error": reference.get("prediction_error")},
        "methods": {m: seen[m]["actions_per_target"] for m in methods if m in seen},
        "controls": {"seen": summary.get("controls", {}).get("seen", {})},
        "tests": {"seen": summary.get("tests", {}).get("seen", {})},
        "primary": {"seen": summary.get("primary", {}).get("seen", {})},
        "gap_closure": {m: gap_closure(seen, m) for m in methods if m not in ("rte", "oracle")},
        "results_dir": str(results_dir),
        "provenance": summary.get("provenance", {}),
    }


def draw_diagnostics(result, index: int) -> pd.DataFrame:
    """:func:`clusterte.report.situation_diagnostics` of one draw's pipeline result."""
    out = result.evaluation.out_dir
    diag = report.situation_diagnostics(
        pd.read_parquet(out / "cases_metrics.parquet"),
        pd.read_parquet(out / "actions.parquet"),
        pd.read_parquet(result.fleet.steps),
        pd.read_parquet(result.fleet.ground_truth),
        methods=DIAGNOSED,
    )
    if not diag.empty:
        diag.insert(0, "draw", index)
    return diag


def diagnostics_markdown(diag: pd.DataFrame) -> list[str]:
    """Where the fleet priors fall short: per method and fleet robots per situation (binned),
    the mean gap closure, prior errors (the method's, and the intact simulated prior's) and the
    mixture's top weight after 5 actions, over every (draw, situation)."""
    if diag.empty:
        return []
    lines = [
        "",
        "## Where the fleet priors fall short (per situation, every draw)",
        "",
        "Gap closure = (rte − method) / (rte − oracle) per situation (situations where the "
        "oracle does not beat rte left out); prior error: the probe set's error before any "
        "action (m), the method's and rte's (the intact simulated prior).",
        "",
        "| method | fleet robots in the situation | situations | gap closure | prior error "
        "| rte's prior error | top weight after 5 |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    for method, g in diag.groupby("method", sort=False):
        for lo, hi in ROBOT_BINS:
            b = g[(g["fleet_robots"] >= lo) & (g["fleet_robots"] <= hi)]
            if b.empty:
                continue
            label = f"{lo}" if lo == hi else (f"{lo}-{hi}" if hi < 10**6 else f">= {lo}")
            lines.append(
                f"| {method} | {label} | {len(b)} | {b['gap_closure'].mean():+.2f} | "
                f"{b['prior_error'].mean():.3f} | {b['prior_error_reference'].mean():.3f} | "
                f"{b['top_weight_5'].mean():.2f} |"
            )
    return lines


def _p(p) -> str:
    return "–" if p is None else ("< 0.001" if p < 0.001 else f"{p:.3f}")


def markdown(summary: dict) -> str:
    """The study's results.md: the positive control per draw first, then every comparison."""
    fmt = _p
    lines = ["# Robustness over drawn deployments", ""]
    lines.append(
        "Per draw: a fleet world, a systematic reality gap (severity g: 1 is the base config's "
        "gap) and robots per situation; seen cases, actions per target, paired Wilcoxon per "
        "draw; pooled: random effects over the draws' mean differences (the draw a random "
        "effect: the question is the family of deployments, not these six), DerSimonian-Laird "
        "tau², Hartung-Knapp interval and p (t with draws − 1 df: with few draws the normal "
        "interval is too narrow)."
    )
    lines += ["", "## Draws", ""]
    lines.append(
        "| draw | g | robots / situation | intact prediction error (m) | oracle − rte (p) | "
        "situations |"
    )
    lines.append("|---:|---:|---:|---:|---:|---|")
    for d in summary["draws"]:
        spec = d["spec"]
        ctrl = (d["primary"]["seen"].get("oracle_vs_rte") or {}) if d["primary"] else {}
        err = d["reality_gap"]["intact_prediction_error"]
        names = ", ".join(spec["situations"])
        diff = ctrl.get("mean_difference")
        lines.append(
            f"| {spec['index']} | {spec['gap_scale']:.2f} | {spec['robots_per_situation']} | "
            f"{'–' if err is None else f'{err:.3f}'} | "
            f"{'–' if diff is None else f'{diff:+.2f}'} ({fmt(ctrl.get('p_value'))}) | {names} |"
        )
    lines += ["", "## Pooled (random effects over draws, Hartung-Knapp)", ""]
    lines.append("| comparison | estimate [95% CI] | p | tau² | I² | gap closure | per draw |")
    lines.append("|---|---:|---:|---:|---:|---:|---|")
    for name, e in summary["pooled"].items():
        per = ", ".join("–" if v is None else f"{v:+.2f}" for v in e["per_draw"])
        if "estimate" not in e:
            lines.append(f"| {name} | – | – | – | – | – | {per} |")
            continue
        closure = e.get("gap_closure")
        lines.append(
            f"| {name.replace('_vs_', ' − ')} | {e['estimate']:+.2f} [{e['ci'][0]:+.2f}, "
            f"{e['ci'][1]:+.2f}] | {fmt(e['p_value'])} | {e['tau2']:.3f} | {e['i2']:.2f} | "
            f"{'–' if closure is None else f'{closure:.2f}'} | {per} |"
        )
    lines.append("")
    return "\n".join(lines)


@flow(name="robustness", log_prints=True)
def robustness(
    config_path: str, dask_address: str | None = None, draws: int | None = None
) -> RobustnessArtifact:
    """Run every draw of ``config_path`` (a robustness config; ``draws``: only the first
    ``draws``) through the pipeline and pool their comparisons."""
    rcfg = load_robustness_config(config_path)
    base_path = rcfg.base_path()
    base_cfg, base_data = load_config(base_path), read_yaml(base_path)
    pairs = rcfg.comparison_pairs()
    design = base_cfg.sim.settings()
    n = rcfg.draws if draws is None else min(draws, rcfg.draws)
    out = base_cfg.stage_dir("robustness", _study_key(Path(config_path), base_path))
    evaluation = {**rcfg.evaluation, "primary": list(rcfg.comparisons)}
    entries, diagnostics = [], []
    with mlflow_run(base_cfg.model_copy(update={"name": rcfg.name}), "robustness") as run:
        run.params({"draws": n, "draw_seed": rcfg.seed, "base": rcfg.base})
        for k in range(n):
            dep = draw_deployment(
                rcfg.seed, k, rcfg.ranges.ranges(), base_cfg.reality.systematic, design
            )
            print(
                f"draw {k + 1}/{n}: gap g = {dep.gap_scale}, {dep.robots_per_situation} robots "
                f"per situation, {', '.join(c.spec.name for c in dep.world.conditions)}"
            )
            path = write_draw(
                base_path,
                base_data,
                dep,
                f"{rcfg.name}-d{k}",
                rcfg.fleet,
                evaluation,
                out / f"draw-{k}",
            )
            result = pipeline(str(path), dask_address)
            entries.append(
                draw_entry(dep, result.evaluation.summary, pairs, result.evaluation.out_dir)
            )
            diagnostics.append(draw_diagnostics(result, k))
        pooled = pool_draws([{"primary": e["primary"]} for e in entries], pairs)
        summary = {
            "draws": entries,
            "pooled": pooled,
            "provenance": {
                "commit": git_commit(),
                "config": rcfg.name,
                "config_key": out.name,
                "machine": numerics.machine(),
            },
        }
        diag = pd.concat(diagnostics, ignore_index=True) if diagnostics else pd.DataFrame()
        write_json(summary, out / "summary.json")
        write_parquet(diag, out / "diagnostics.parquet")
        write_text(
            markdown(summary) + "\n".join(diagnostics_markdown(diag)) + "\n", out / "results.md"
        )
        save_figure(report.plot_forest(summary), out / "forest.png")
        save_figure(report.plot_gap_closure(summary), out / "gap_closure.png")
        for name, e in pooled.items():
            if "estimate" in e:
                run.metrics({f"pooled.{name}": e["estimate"], f"pooled.{name}.p": e["p_value"]})
        for f in (
            "summary.json",
            "results.md",
            "forest.png",
            "gap_closure.png",
            "diagnostics.parquet",
        ):
            run.artifact(out / f)
    print(json.dumps({k: v.get("estimate") for k, v in pooled.items()}, indent=2))
    print(f"\nresults: {out / 'results.md'}")
    return RobustnessArtifact(out, summary)
