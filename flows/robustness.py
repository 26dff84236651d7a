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
import time
from dataclasses import dataclass
from pathlib import Path

import pandas as pd
import yaml
from prefect import flow

from clusterte import numerics, report
from clusterte.config import (
    ExperimentConfig,
    RobustnessConfig,
    load_config,
    load_robustness_config,
)
from clusterte.density import dose_response_table, half_closure_level, plot_dose_response
from clusterte.methods import CONTROL, INTACT_REFERENCE, REFERENCE, methods_where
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
from clusterte.sim.world import SimSettings
from flows import provenance
from flows.density import DensityResult, density_response
from flows.pipeline import clock, pipeline
from flows.provenance import COMMITTED, compare_with_committed, git_commit
from flows.tracking import mlflow_run
from tasks.artifacts import EvaluationFiles
from tasks.common import save_figure, write_json, write_parquet, write_text

#: The study's Markdown is the library's (:mod:`clusterte.report`, issue #31); these names
#: stay importable from here.
ROBOT_BINS = report.ROBOT_BINS
markdown = report.robustness_markdown
diagnostics_markdown = report.robustness_diagnostics_markdown


@dataclass(frozen=True)
class RobustnessFiles:
    """The study's files in its folder (``outputs/robustness/<key>/``), each named once: what
    the study writes and, by :meth:`published`, what :func:`publish` copies to
    ``docs/results/``."""

    out_dir: Path

    @property
    def summary(self) -> Path:
        return self.out_dir / "summary.json"

    @property
    def results(self) -> Path:
        return self.out_dir / "results.md"

    @property
    def forest(self) -> Path:
        return self.out_dir / "forest.png"

    @property
    def gap_closure(self) -> Path:
        return self.out_dir / "gap_closure.png"

    @property
    def diagnostics(self) -> Path:
        """Per draw, method and situation (:func:`draw_diagnostics`)."""
        return self.out_dir / "diagnostics.parquet"

    @property
    def dose_response(self) -> Path:
        """The pooled dose-response table (when the study ran one)."""
        return self.out_dir / "dose_response.parquet"

    @property
    def dose_response_draws(self) -> Path:
        """The dose-response per draw (a ``draw`` column)."""
        return self.out_dir / "dose_response_draws.parquet"

    @property
    def dose_response_plot(self) -> Path:
        return self.out_dir / "dose_response.png"

    def published(self) -> list[tuple[Path, str]]:
        """(file, its committed name with ``{name}`` for the study's name) for what
        :func:`publish` copies: ``{name}-<file>``, plots ``{name}_<file>``; the dose-response's
        files if the study wrote them (its folder is keyed by its config, density included)."""
        files = [self.summary, self.results, self.forest, self.gap_closure, self.diagnostics]
        if self.dose_response.is_file():
            files += [self.dose_response, self.dose_response_draws, self.dose_response_plot]
        return [(f, f"{{name}}{'_' if f.suffix == '.png' else '-'}{f.name}") for f in files]


@dataclass(frozen=True)
class RobustnessArtifact:
    """The study's folder and its summary (``draws``, ``pooled``, ``provenance``)."""

    out_dir: Path
    summary: dict
    # How the summary compares with the committed one (flows.provenance.Reproduction.verdict).
    reproduction: str = "missing"
    reproduction_line: str = ""

    @property
    def files(self) -> RobustnessFiles:
        return RobustnessFiles(self.out_dir)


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
    clustering: dict | None = None,
) -> Path:
    """One draw's config, its world and a copy of the base's condition files, in ``out``
    (the same relative paths as beside the base: the design-time stages' keys stay the same)."""
    data = draw_config(base_data, deployment, name, fleet, evaluation, clustering)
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
    return [m for m in methods if m not in (REFERENCE, CONTROL)]


def draw_closures(results_dir: Path, methods) -> dict[str, ClosureData | None]:
    """Each method's paired seen cases with rte and the oracle in one draw (its
    ``cases_metrics.parquet``: case rows, planner replicates averaged), for the Fieller
    intervals of its gap closure (:func:`clusterte.robustness.closure_data`)."""
    cases = pd.read_parquet(EvaluationFiles(Path(results_dir)).case_metrics)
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
    reference = summary["methods"].get("reference", {}).get(INTACT_REFERENCE, {})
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
    files = result.evaluation.files
    diag = report.situation_diagnostics(
        pd.read_parquet(files.case_metrics),
        pd.read_parquet(files.actions),
        pd.read_parquet(result.fleet.steps),
        pd.read_parquet(result.fleet.ground_truth),
        methods=methods_where(lambda s: s.diagnosed),
    )
    if not diag.empty:
        diag.insert(0, "draw", index)
    return diag


def publish(out_dir: Path, name: str, committed: Path = COMMITTED) -> list[Path]:
    """Copy a study's files (:meth:`RobustnessFiles.published`: summary, results, plots and
    the per-draw diagnostics, one table with a ``draw`` column) from ``out_dir`` to
    ``committed`` (:func:`flows.provenance.publish`)."""
    files = [(path.name, dst) for path, dst in RobustnessFiles(Path(out_dir)).published()]
    return provenance.publish(out_dir, name, files, committed)


@dataclass(frozen=True)
class _Study:
    """What every draw of a study shares: its configs, comparisons and folder."""

    rcfg: RobustnessConfig
    base_path: Path
    base_cfg: ExperimentConfig
    base_data: dict
    pairs: list
    design: SimSettings
    n: int
    out: Path
    evaluation: dict

    @property
    def files(self) -> RobustnessFiles:
        return RobustnessFiles(self.out)


@dataclass(frozen=True)
class _DrawResult:
    """One draw's summary entry, paired closure data, diagnostics and dose-response."""

    entry: dict
    closures: dict[str, ClosureData | None]
    diagnostics: pd.DataFrame
    density: DensityResult | None


def _study(config_path: str, draws: int | None) -> _Study:
    rcfg = load_robustness_config(config_path)
    base_path = rcfg.base_path()
    base_cfg = load_config(base_path)
    return _Study(
        rcfg=rcfg,
        base_path=base_path,
        base_cfg=base_cfg,
        base_data=read_yaml(base_path),
        pairs=rcfg.comparison_pairs(),
        design=base_cfg.sim.settings(),
        n=rcfg.draws if draws is None else min(draws, rcfg.draws),
        out=base_cfg.stage_dir("robustness", _study_key(Path(config_path), base_path)),
        evaluation={**rcfg.evaluation, "primary": list(rcfg.comparisons)},
    )


def _run_draw(study: _Study, k: int, dask_address: str | None) -> _DrawResult:
    """Draw ``k``'s deployment, its config, its pipeline and what the study keeps of it."""
    rcfg, base_cfg = study.rcfg, study.base_cfg
    dep = draw_deployment(
        rcfg.seed, k, rcfg.ranges.ranges(), base_cfg.reality.systematic, study.design
    )
    print(
        f"draw {k + 1}/{study.n} (deployment seed {dep.seed}): gap g = {dep.gap_scale}, "
        f"{dep.n_robots} robots: "
        + ", ".join(f"{name} {c}" for name, c in dep.situation_counts().items())
    )
    path = write_draw(
        study.base_path,
        study.base_data,
        dep,
        f"{rcfg.name}-d{k}",
        rcfg.fleet,
        study.evaluation,
        study.out / f"draw-{k}",
        rcfg.clustering,
    )
    result = pipeline(str(path), dask_address)
    results_dir = result.evaluation.out_dir
    closures = draw_closures(results_dir, closed_methods(study.pairs))
    entry = draw_entry(dep, result.evaluation.summary, study.pairs, results_dir, closures)
    model = ClusterModel.load(result.clusters.model_dir)
    entry["calibration"] = calibration_entry(model.calibration)
    diagnostics = draw_diagnostics(result, k)
    density = None
    if rcfg.density is not None:
        density = density_response(
            load_config(path),
            result.fleet,
            result.evaluation,
            rcfg.density.levels,
            rcfg.density.methods,
            rcfg.density.planner_seeds,
            dask_address,
        )
    return _DrawResult(entry, closures, diagnostics, density)


def _run_draws(study: _Study, dask_address: str | None) -> list[_DrawResult]:
    """Every draw in order, with a line after each: its time, the study's and what is left at
    the pace so far (a draw from the cache takes seconds, so the estimate falls on a rerun)."""
    results: list[_DrawResult] = []
    began = time.perf_counter()
    for k in range(study.n):
        start = time.perf_counter()
        results.append(_run_draw(study, k, dask_address))
        now = time.perf_counter()
        left = (now - began) / (k + 1) * (study.n - k - 1)
        print(
            f"draw {k + 1}/{study.n} done in {clock(now - start)} "
            f"(study {clock(now - began)}; about {clock(left)} left at this pace)"
        )
    return results


def _study_summary(study: _Study, draws: list[_DrawResult]) -> dict:
    """The draws' entries, their pooled comparisons and the study's provenance."""
    entries = [d.entry for d in draws]
    pooled = pool_draws(
        [{"primary": e["primary"]} for e in entries],
        study.pairs,
        closures=[d.closures for d in draws],
    )
    return {
        "draws": entries,
        "pooled": pooled,
        "provenance": {
            "commit": git_commit(),
            "config": study.rcfg.name,
            "config_key": study.out.name,
            "machine": numerics.machine(),
        },
    }


def _dose_response(study: _Study, summary: dict, draws: list[_DrawResult]) -> None:
    """Pool the draws' dose-responses into ``summary["dose_response"]`` and write their tables
    and plot; nothing when the study ran none."""
    done = [(k, d.density) for k, d in enumerate(draws) if d.density is not None]
    if not done:
        return
    per_draw = pd.concat([dr.table.assign(draw=k) for k, dr in done], ignore_index=True)
    pooled_density = dose_response_table([dr.data for _, dr in done])
    summary["dose_response"] = {
        "pooled": pooled_density.to_dict(orient="records"),
        "half_closure_level": {
            m: half_closure_level(pooled_density, m) for m in study.rcfg.density.methods
        },
    }
    files = study.files
    write_parquet(per_draw, files.dose_response_draws)
    write_parquet(pooled_density, files.dose_response)
    save_figure(plot_dose_response(per_draw, pooled_density), files.dose_response_plot)


def _write_results(files: RobustnessFiles, summary: dict, draws: list[_DrawResult]) -> None:
    """The study's summary, diagnostics, results.md and its forest and gap-closure plots."""
    diagnostics = [d.diagnostics for d in draws]
    diag = pd.concat(diagnostics, ignore_index=True) if diagnostics else pd.DataFrame()
    write_json(summary, files.summary)
    write_parquet(diag, files.diagnostics)
    write_text(report.robustness_results_markdown(summary, diag), files.results)
    save_figure(report.plot_forest(summary), files.forest)
    save_figure(report.plot_gap_closure(summary), files.gap_closure)


def _log_pooled(run, pooled: dict) -> None:
    """Each pooled comparison with an estimate, its p-values and gap closure, as run metrics."""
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
    study = _study(config_path, draws)
    rcfg, out = study.rcfg, study.out
    with mlflow_run(study.base_cfg.model_copy(update={"name": rcfg.name}), "robustness") as run:
        run.params({"draws": study.n, "draw_seed": rcfg.seed, "base": rcfg.base})
        results = _run_draws(study, dask_address)
        summary = _study_summary(study, results)
        _dose_response(study, summary, results)
        _write_results(study.files, summary, results)
        _log_pooled(run, summary["pooled"])
        for path, _ in study.files.published():
            run.artifact(path)
        # before publishing, which would compare the summary with itself
        reproduction = compare_with_committed(summary, rcfg.name)
        if publish_results:
            for path in publish(out, rcfg.name):
                print(f"published {path}")
    pooled = summary["pooled"]
    print(json.dumps({k: v.get("estimate") for k, v in pooled.items()}, indent=2))
    print(f"\nresults: {study.files.results}")
    print(reproduction.line)
    return RobustnessArtifact(out, summary, reproduction.verdict, reproduction.line)
