"""The robustness study (issue #23): the pipeline over a family of drawn deployments, pooled.

Each draw (:func:`clusterte.robustness.draw_deployment`) is written as an experiment config of
its own (``outputs/robustness/<key>/draw-<k>/config.yaml`` with its ``conditions/world.yaml``)
and run by :func:`flows.pipeline.pipeline`: the design-time stages are the base config's
(cached, seeded by the base's ``seed``), the fleet, re-clustering and evaluation the draw's
(seeded by its own ``deployment_seed``). The draws' summaries are pooled by random effects
(:func:`clusterte.robustness.pool_draws`: Holm over the declared comparisons, Fieller
intervals of every gap closure from each draw's paired cases) into ``summary.json``,
``results.md``, a forest plot per comparison and ``diagnostics.parquet`` (per draw, method and
situation); :func:`publish` copies them to ``docs/results/``.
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
from clusterte.density import dose_response_table, half_closure_level, plot_dose_response
from clusterte.priors import ClusterModel
from clusterte.robustness import (
    ClosureData,
    calibration_entry,
    closure_data,
    draw_config,
    draw_deployment,
    draw_gap_closure,
    gap_closure,
    pool_draws,
)
from clusterte.sim.conditions import read_yaml
from flows import provenance
from flows.density import density_response
from flows.pipeline import pipeline
from flows.provenance import COMMITTED, git_commit
from flows.tracking import mlflow_run
from tasks.common import save_figure, write_json, write_parquet, write_text

#: The methods whose shortfall against the oracle is diagnosed per situation.
DIAGNOSED = ("proposed", "proposed_sub", "proposed_hybrid", "proposed_cal", "fleet_pooled")
#: Fleet robots per situation, binned for the pooled diagnostics table.
ROBOT_BINS = ((0, 0), (1, 3), (4, 6), (7, 10**6))
#: What :func:`publish` copies to ``docs/results/``: the study's file -> its committed name
#: (``{name}``: the robustness config's name).
PUBLISHED = (
    ("summary.json", "{name}-summary.json"),
    ("results.md", "{name}-results.md"),
    ("forest.png", "{name}_forest.png"),
    ("gap_closure.png", "{name}_gap_closure.png"),
    ("diagnostics.parquet", "{name}-diagnostics.parquet"),
)
#: Published too when the study ran its dose-response (``density`` in its config).
PUBLISHED_DENSITY = (
    ("dose_response.parquet", "{name}-dose_response.parquet"),
    ("dose_response_draws.parquet", "{name}-dose_response_draws.parquet"),
    ("dose_response.png", "{name}_dose_response.png"),
)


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


def closed_methods(pairs) -> list[str]:
    """The methods whose gap closure each draw reports: every method of ``pairs`` but rte and
    the oracle."""
    methods = sorted({a for a, _ in pairs} | {b for _, b in pairs})
    return [m for m in methods if m not in ("rte", "oracle")]


def draw_closures(results_dir: Path, methods) -> dict[str, ClosureData | None]:
    """Each method's paired seen cases with rte and the oracle in one draw (its
    ``cases_metrics.parquet``: case rows, planner replicates averaged), for the Fieller
    intervals of its gap closure (:func:`clusterte.robustness.closure_data`)."""
    cases = pd.read_parquet(Path(results_dir) / "cases_metrics.parquet")
    return {m: closure_data(cases, m) for m in methods}


def draw_entry(
    deployment,
    summary: dict,
    pairs,
    results_dir: Path,
    closures: dict[str, ClosureData | None] | None = None,
) -> dict:
    """What the robustness summary keeps of one draw: its spec (its deployment seed and each
    situation's fleet robots included), reality gap (the intact robot's on-policy prediction
    error under the intact simulated prior, from the reference episodes), controls, tests and
    primary family on seen cases, and each method's gap closure with its Fieller interval
    (``closures``: from the paired cases, :func:`clusterte.robustness.draw_gap_closure`;
    without, the ratio of the method means and no interval)."""
    seen = summary["methods"].get("seen", {})
    reference = summary["methods"].get("reference", {}).get("no_adapt", {})
    methods = sorted({a for a, _ in pairs} | {b for _, b in pairs})
    closed = closed_methods(pairs)
    if closures is None:
        closure = {m: gap_closure(seen, m) for m in closed}
        closure_ci = {m: None for m in closed}
    else:
        fieller = {m: draw_gap_closure(closures.get(m)).to_json() for m in closed}
        closure = {m: g["gap_closure"] for m, g in fieller.items()}
        closure_ci = {m: g["gap_closure_ci"] for m, g in fieller.items()}
    return {
        "spec": deployment.to_json(),
        "reality_gap": {"intact_prediction_error": reference.get("prediction_error")},
        "methods": {m: seen[m]["actions_per_target"] for m in methods if m in seen},
        "controls": {"seen": summary.get("controls", {}).get("seen", {})},
        "tests": {"seen": summary.get("tests", {}).get("seen", {})},
        "primary": {"seen": summary.get("primary", {}).get("seen", {})},
        "gap_closure": closure,
        "gap_closure_ci": closure_ci,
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
    mixture's top weight after 5 actions, over the (draw, situation)s with data: those where
    the oracle beats rte (a gap closure that is not NaN); every column and the count are over
    these, and the situations left out are counted below the table."""
    if diag.empty:
        return []
    lines = [
        "",
        "## Where the fleet priors fall short (per situation, every draw)",
        "",
        "Gap closure = (rte − method) / (rte − oracle) per situation; a (draw, situation) where "
        "the oracle does not beat rte has no closure and is left out of every column (counted "
        "below); prior error: the probe set's error before any action (m), the method's and "
        "rte's (the intact simulated prior).",
        "",
        "| method | fleet robots in the situation | situations with a closure | gap closure "
        "| prior error | rte's prior error | top weight after 5 |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    with_data = diag[diag["gap_closure"].notna()]
    if with_data.empty:
        lines = [*lines[:-2], "No (draw, situation) has a closure."]
    for method, g in with_data.groupby("method", sort=False):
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
    rows = diag.groupby("method", sort=False)["gap_closure"]
    left_out = {m: (int(g.isna().sum()), len(g)) for m, g in rows}
    if any(n for n, _ in left_out.values()):
        lines += [
            "",
            "Left out (no closure: the oracle does not beat rte there), of the (draw, "
            "situation)s with seen cases: "
            + ", ".join(f"{m} {n} of {total}" for m, (n, total) in left_out.items())
            + ".",
        ]
    return lines


def _p(p) -> str:
    return "–" if p is None else ("< 0.001" if p < 0.001 else f"{p:.3f}")


def _closure(value, ci) -> str:
    """A gap closure and its interval: ``0.43 [0.22, 0.64]``, ``[unbounded]`` without one."""
    if value is None:
        return "–"
    interval = "unbounded" if ci is None else f"{ci[0]:+.2f}, {ci[1]:+.2f}"
    return f"{value:+.2f} [{interval}]"


def _fleet(spec: dict) -> str:
    """A draw's fleet robots per situation: ``3-8 (mean 5.1)``."""
    counts = spec.get("robots_by_situation")
    if not counts:
        return str(spec["robots_per_situation"])
    return f"{min(counts)}–{max(counts)} (mean {sum(counts) / len(counts):.1f})"


def markdown(summary: dict) -> str:
    """The study's results.md: the draws and their positive control first, each draw's gap
    closures, then every pooled comparison (Holm-adjusted p and gap closure with intervals)."""
    fmt = _p
    draws = summary["draws"]
    lines = ["# Robustness over drawn deployments", ""]
    lines.append(
        "Per draw: a fleet world, a systematic reality gap (severity g: 1 is the base config's "
        "gap), a number of fleet robots in each situation and a deployment seed of its own "
        "(fleet robots, test cases, targets, planner seeds, jitter; the design-time stages are "
        "the base config's); seen cases, actions per target, paired Wilcoxon per draw; pooled: "
        "random effects over the draws' mean differences (the draw a random effect: the "
        "question is the family of deployments, not these draws), DerSimonian-Laird tau², "
        "Hartung-Knapp interval and p (t with draws − 1 df: with few draws the normal interval "
        "is too narrow), Holm over the declared comparisons. Gap closure (rte − method) / "
        "(rte − oracle) with Fieller's 95 % interval: per draw from the paired cases (t with "
        "cases − 1 df, the covariance of the two differences from their shared rte), pooled "
        "from random effects on each draw's method − rte − closure × (oracle − rte); "
        "unbounded where the control (oracle − rte) is not significant."
    )
    lines += ["", "## Draws", ""]
    lines.append(
        "| draw | seed | g | fleet robots per situation | intact prediction error (m) | "
        "oracle − rte (p) | situations (fleet robots) |"
    )
    lines.append("|---:|---:|---:|---:|---:|---:|---|")
    for d in draws:
        spec = d["spec"]
        ctrl = (d["primary"]["seen"].get("oracle_vs_rte") or {}) if d["primary"] else {}
        err = d["reality_gap"]["intact_prediction_error"]
        counts = spec.get("robots_by_situation") or [None] * len(spec["situations"])
        names = ", ".join(
            name if n is None else f"{name} ({n})"
            for name, n in zip(spec["situations"], counts, strict=True)
        )
        diff = ctrl.get("mean_difference")
        lines.append(
            f"| {spec['index']} | {spec.get('seed', '–')} | {spec['gap_scale']:.2f} | "
            f"{_fleet(spec)} | {'–' if err is None else f'{err:.3f}'} | "
            f"{'–' if diff is None else f'{diff:+.2f}'} ({fmt(ctrl.get('p_value'))}) | {names} |"
        )
    methods = list(dict.fromkeys(m for d in draws for m in d.get("gap_closure", {})))
    if methods:
        lines += ["", "## Gap closure per draw (Fieller 95 % interval, seen cases)", ""]
        lines.append("| draw | " + " | ".join(methods) + " |")
        lines.append("|---:|" + "---:|" * len(methods))
        for d in draws:
            ci = d.get("gap_closure_ci") or {}
            cells = [_closure(d["gap_closure"].get(m), ci.get(m)) for m in methods]
            lines.append(f"| {d['spec']['index']} | " + " | ".join(cells) + " |")
    calibrated = [d for d in draws if d.get("calibration")]
    if calibrated:
        lines += [
            "",
            "## The calibration each draw's fleet chose (proposed_temper, proposed_cal)",
            "",
        ]
        lines.append(
            "Leave-one-experience-out replay on the draw's own fleet experiences "
            "(`clusterte.adapt.calibration`): tau² as a multiple of the cluster noise, the "
            "evidence's temper, and the mean log predictive density per replayed step at the "
            "chosen point and at proposed_sub's own (tau² 0, temper 1)."
        )
        lines += [
            "",
            "| draw | tau² scale | temper | log score | proposed_sub's | experiences (steps) "
            "| moment tau² (dx, dy, dyaw) |",
            "|---:|---:|---:|---:|---:|---:|---|",
        ]
        for d in calibrated:
            c = d["calibration"]
            score, plain = c.get("log_score"), c.get("log_score_uncalibrated")
            lines.append(
                f"| {d['spec']['index']} | {c['tau_scale']:g} | {c['temper']:g} | "
                f"{'–' if score is None else f'{score:.3f}'} | "
                f"{'–' if plain is None else f'{plain:.3f}'} | "
                f"{c.get('n_experiences')} ({c.get('n_steps')}) | "
                + ", ".join(f"{v:.2g}" for v in c["between_var"])
                + " |"
            )
    dose = summary.get("dose_response")
    if dose:
        lines += ["", "## Dose-response within worlds (robots per situation, nested subsets)", ""]
        lines.append(
            "Each draw's fleet methods re-fitted on the first n fleet robots of every situation "
            "(a situation with fewer keeps all of them) and run on the draw's seen cases with "
            "its test robots, targets and planner seeds; gap closure against the draw's own "
            "rte and oracle episodes, pooled over draws (Fieller on random effects)."
        )
        lines += ["", "| method | robots per situation | draws | gap closure [95% CI] |",
                  "|---|---:|---:|---:|"]  # fmt: skip
        for r in dose["pooled"]:
            ci = None if r["ci_low"] is None else (r["ci_low"], r["ci_high"])
            lines.append(
                f"| {r['method']} | {r['robots_per_situation']} | {r['draws']} | "
                f"{_closure(r['gap_closure'], ci)} |"
            )
        halves = ", ".join(
            f"{m}: {'not reached' if n is None else n}"
            for m, n in dose["half_closure_level"].items()
        )
        lines += [
            "",
            f"Fewest robots per situation with a pooled closure of at least 0.5: {halves}.",
        ]
    lines += ["", "## Pooled (random effects over draws, Hartung-Knapp)", ""]
    lines.append(
        "| comparison | estimate [95% CI] | p | p (Holm) | tau² | I² | gap closure [95% CI] "
        "| per draw |"
    )
    lines.append("|---|---:|---:|---:|---:|---:|---:|---|")
    for name, e in summary["pooled"].items():
        per = ", ".join("–" if v is None else f"{v:+.2f}" for v in e["per_draw"])
        label = name.replace("_vs_", " − ")
        if "estimate" not in e:
            lines.append(f"| {label} | – | – | – | – | – | – | {per} |")
            continue
        lines.append(
            f"| {label} | {e['estimate']:+.2f} [{e['ci'][0]:+.2f}, {e['ci'][1]:+.2f}] | "
            f"{fmt(e['p_value'])} | {fmt(e.get('p_holm'))} | {e['tau2']:.3f} | "
            f"{e['i2']:.2f} | {_closure(e.get('gap_closure'), e.get('gap_closure_ci'))} | "
            f"{per} |"
        )
    lines.append("")
    return "\n".join(lines)


def publish(out_dir: Path, name: str, committed: Path = COMMITTED) -> list[Path]:
    """Copy a study's files (:data:`PUBLISHED`: summary, results, plots and the per-draw
    diagnostics, one table with a ``draw`` column) from ``out_dir`` to ``committed``
    (:func:`flows.provenance.publish`)."""
    files = PUBLISHED
    if (Path(out_dir) / PUBLISHED_DENSITY[0][0]).is_file():
        files = files + PUBLISHED_DENSITY
    return provenance.publish(out_dir, name, files, committed)


@flow(name="robustness", log_prints=True)
def robustness(
    config_path: str,
    dask_address: str | None = None,
    draws: int | None = None,
    publish_results: bool = False,
) -> RobustnessArtifact:
    """Run every draw of ``config_path`` (a robustness config; ``draws``: only the first
    ``draws``) through the pipeline and pool their comparisons; ``publish_results``: copy the
    study's files to ``docs/results/`` (:func:`publish`)."""
    rcfg = load_robustness_config(config_path)
    base_path = rcfg.base_path()
    base_cfg, base_data = load_config(base_path), read_yaml(base_path)
    pairs = rcfg.comparison_pairs()
    design = base_cfg.sim.settings()
    n = rcfg.draws if draws is None else min(draws, rcfg.draws)
    out = base_cfg.stage_dir("robustness", _study_key(Path(config_path), base_path))
    evaluation = {**rcfg.evaluation, "primary": list(rcfg.comparisons)}
    entries, diagnostics, closures, density_tables, density_data = [], [], [], [], []
    with mlflow_run(base_cfg.model_copy(update={"name": rcfg.name}), "robustness") as run:
        run.params({"draws": n, "draw_seed": rcfg.seed, "base": rcfg.base})
        for k in range(n):
            dep = draw_deployment(
                rcfg.seed, k, rcfg.ranges.ranges(), base_cfg.reality.systematic, design
            )
            print(
                f"draw {k + 1}/{n} (deployment seed {dep.seed}): gap g = {dep.gap_scale}, "
                f"{dep.n_robots} robots: "
                + ", ".join(f"{name} {c}" for name, c in dep.situation_counts().items())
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
            results_dir = result.evaluation.out_dir
            closures.append(draw_closures(results_dir, closed_methods(pairs)))
            entries.append(
                draw_entry(dep, result.evaluation.summary, pairs, results_dir, closures[-1])
            )
            model = ClusterModel.load(result.clusters.model_dir)
            entries[-1]["calibration"] = calibration_entry(model.calibration)
            diagnostics.append(draw_diagnostics(result, k))
            if rcfg.density is not None:
                dr = density_response(
                    load_config(path),
                    result.fleet,
                    result.evaluation,
                    rcfg.density.levels,
                    rcfg.density.methods,
                    rcfg.density.planner_seeds,
                    dask_address,
                )
                density_tables.append(dr.table.assign(draw=k))
                density_data.append(dr.data)
        pooled = pool_draws([{"primary": e["primary"]} for e in entries], pairs, closures=closures)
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
        if density_tables:
            per_draw = pd.concat(density_tables, ignore_index=True)
            pooled_density = dose_response_table(density_data)
            summary["dose_response"] = {
                "pooled": pooled_density.to_dict(orient="records"),
                "half_closure_level": {
                    m: half_closure_level(pooled_density, m) for m in rcfg.density.methods
                },
            }
            write_parquet(per_draw, out / "dose_response_draws.parquet")
            write_parquet(pooled_density, out / "dose_response.parquet")
            save_figure(plot_dose_response(per_draw, pooled_density), out / "dose_response.png")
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
                run.metrics(
                    {
                        f"pooled.{name}": e["estimate"],
                        f"pooled.{name}.p": e["p_value"],
                        f"pooled.{name}.p_holm": e["p_holm"],
                        f"pooled.{name}.gap_closure": e["gap_closure"],
                    }
                )
        for f, _ in PUBLISHED + (PUBLISHED_DENSITY if density_tables else ()):
            run.artifact(out / f)
        if publish_results:
            for path in publish(out, rcfg.name):
                print(f"published {path}")
    print(json.dumps({k: v.get("estimate") for k, v in pooled.items()}, indent=2))
    print(f"\nresults: {out / 'results.md'}")
    return RobustnessArtifact(out, summary)
