"""Stage 6: every method on the same held-out test cases; paired statistics and plots.

Test cases are (a) new draws of the fleet's hidden situations and (b) novel conditions that no
fleet robot saw. Every method faces the same conditions, targets and seeds. Episodes are cached
on their content, so evaluating on extra conditions or writing the report elsewhere (``--out``)
runs only the episodes that are new.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pandas as pd
from prefect import flow

from clusterte.cases import CaseSetup, case_jobs, left_out_rows, sample_test_cases
from clusterte.config import ExperimentConfig
from clusterte.fleet import TaskSettings, robot_reality
from clusterte.methods import OracleTable, Row, method_spec, methods_where, model_parts_of
from clusterte.sim.conditions import load_condition_list
from clusterte.sim.world import SimSettings
from flows.conditions import submit_condition, submit_reset_free
from flows.provenance import compare_with_committed, provenance, provenance_markdown
from flows.tracking import mlflow_run
from tasks.adapt import run_robot_batch
from tasks.artifacts import (
    ClusterArtifact,
    EvaluationArtifact,
    EvaluationFiles,
    FleetArtifact,
    Repertoire,
)
from tasks.caching import task_key
from tasks.common import write_json, write_parquet, write_text
from tasks.evaluate import (
    fleet_baseline_priors,
    fraction_model,
    left_out_model,
    oracle_prior,
    oracle_rf_prior,
)
from tasks.experiences import fit_record
from tasks.report import write_report

METRICS = (
    "actions_per_target",
    "actions_per_reached_target",
    "miss_rate",
    "flips",
    "success_rate",
    "capability_recovered",
    "collisions",
    "prediction_error",
)


#: The test robots' outcome tables in flight (Prefect futures): table kind -> robot ->
#: (table, noise table or None).
PendingOracleTables = dict[OracleTable, dict[tuple[str, SimSettings], tuple[Any, Any]]]


def submit_oracle_tables(
    cfg: ExperimentConfig,
    repertoire: Repertoire,
    robots: list[tuple[str, SimSettings]],
    methods,
    dask_address,
) -> PendingOracleTables:
    """Start the rollouts of the outcome tables that ``methods`` adapt with, on each test robot
    (a test robot is its condition and its physics: the design simulator's, or its reality's).

    ``OracleTable.RESET``: the repertoire from a reset on that robot plus its measured
    reset-free noise; ``RESET_FREE``: ``evaluation.oracle_rf_chains`` reset-free chains over the
    whole repertoire (their mean is the prior, their spread its noise).
    """
    kinds = {method_spec(m).oracle for m in methods}
    tables: PendingOracleTables = {}
    if OracleTable.RESET in kinds:
        tables[OracleTable.RESET] = {
            r: (
                submit_condition(cfg, repertoire, r[0], dask_address, r[1]),
                submit_reset_free(cfg, repertoire, r[0], dask_address, settings=r[1])
                if cfg.conditions.noise_chains
                else None,
            )
            for r in robots
        }
    if OracleTable.RESET_FREE in kinds:
        n = cfg.evaluation.oracle_rf_chains
        tables[OracleTable.RESET_FREE] = {
            r: (
                submit_reset_free(
                    cfg,
                    repertoire,
                    r[0],
                    dask_address,
                    all_policies=True,
                    n_chains=n,
                    settings=r[1],
                ),
                None,
            )
            for r in robots
        }
    return tables


def oracle_priors(
    cfg: ExperimentConfig, repertoire: Repertoire, pending: PendingOracleTables
) -> dict[OracleTable, dict[tuple[str, SimSettings], str]]:
    """Each test robot's oracle priors from its tables: table kind -> (spec JSON, physics) ->
    ``.npz``."""
    out: dict[OracleTable, dict[tuple[str, SimSettings], str]] = {}
    default_noise = tuple(cfg.clustering.kernel.noise_var)
    folder = cfg.stage_dir("oracle_tables", repertoire.repertoire_id)
    for kind, per_robot in pending.items():
        out[kind] = {}
        for r, (table_future, noise_future) in per_robot.items():
            table = table_future.result()
            if kind is OracleTable.RESET:
                noise = noise_future.result() if noise_future is not None else None
                inputs = (table.stem, noise and noise.stem, default_noise)
                path = folder / (task_key(oracle_prior, *inputs) + ".npz")
                out[kind][r] = str(oracle_prior(table, noise, default_noise, path))
            else:
                path = folder / (task_key(oracle_rf_prior, table.stem, "rf") + ".npz")
                out[kind][r] = str(oracle_rf_prior(table, path))
    return out


def evaluation_cases(cfg: ExperimentConfig, test_conditions: str | None = None) -> pd.DataFrame:
    """The test cases: draws of the fleet's hidden situations and the novel conditions
    (``test_conditions``, a condition file, replaces the config's novel set)."""
    ev = cfg.evaluation
    novel = load_condition_list(test_conditions) if test_conditions else cfg.novel_conditions()
    return sample_test_cases(
        cfg.world_distribution(), novel, ev.n_seen, ev.novel_seeds, cfg.deployment_stage_seed
    )


def case_robots(cfg: ExperimentConfig, cases: pd.DataFrame) -> dict[str, tuple[str, SimSettings]]:
    """Each case's test robot: its condition and its physics (its reality, if any)."""
    settings, reality = cfg.sim.settings(), cfg.reality.deployed()
    return {
        c.case: (
            c.spec,
            robot_reality(reality, settings, cfg.deployment_stage_seed, int(c.seed))[0],
        )
        for c in cases.itertuples()
    }


def start_oracle_tables(
    cfg: ExperimentConfig,
    repertoire: Repertoire,
    test_conditions: str | None = None,
    dask_address: str | None = None,
) -> PendingOracleTables:
    """The evaluation's oracle tables started early: they read only the repertoire and the
    config, so :func:`flows.pipeline.pipeline` rolls them out while it re-clusters (a
    single-core stage); :func:`evaluate` gets the same futures (a table is submitted once per
    process, :func:`flows.conditions.submit_condition`)."""
    robots = case_robots(cfg, evaluation_cases(cfg, test_conditions))
    methods = list(cfg.evaluation.methods)
    return submit_oracle_tables(
        cfg, repertoire, list(dict.fromkeys(robots.values())), methods, dask_address
    )


def fraction_models(cfg: ExperimentConfig, fleet: FleetArtifact, clusters: ClusterArtifact):
    """Cluster model directory per fleet fraction (1.0: the re-clustering stage's model)."""
    models: dict[float, str | None] = {1.0: str(clusters.model_dir)}
    curve = methods_where(lambda s: s.fleet_fractions, among=cfg.evaluation.methods)
    parts = tuple(sorted(model_parts_of(curve)))
    for f in cfg.evaluation.collab_fractions:
        if f < 1.0:
            inputs = (fleet, cfg.clustering, cfg.deployment_stage_seed, f, parts)
            out = cfg.stage_dir("models", "fractions", task_key(fraction_model, *inputs))
            path = fraction_model(*inputs, out)
            models[f] = str(path) if path else None
    return models


def fleet_baselines(
    cfg: ExperimentConfig, fleet: FleetArtifact, clusters: ClusterArtifact, methods
) -> dict[str, str]:
    """The fleet-learned priors of the attribution baselines among ``methods`` (issue #22):
    method -> model directory or kernels file (none needed: ``{}``)."""
    needed = methods_where(lambda s: s.fleet_prior is not None, methods)
    if not needed:
        return {}
    inputs = (
        fleet,
        clusters.model_dir,
        cfg.clustering,
        tuple(cfg.rte.lengthscale_bounds),
        cfg.deployment_stage_seed,
        needed,
    )
    out = cfg.stage_dir("models", "baselines", task_key(fleet_baseline_priors, *inputs))
    return fleet_baseline_priors(*inputs, out)


def left_out_models(
    cfg: ExperimentConfig, fleet: FleetArtifact, cases: pd.DataFrame
) -> dict[str, str]:
    """Per situation of the seen cases, the cluster model fitted without its experiences."""
    out = {}
    for situation in sorted(set(cases.loc[cases["test_set"] == "seen", "condition"])):
        inputs = (fleet, cfg.clustering, cfg.deployment_stage_seed, situation)
        path = left_out_model(
            *inputs, cfg.stage_dir("models", "left_out", task_key(left_out_model, *inputs))
        )
        if path is not None:
            out[situation] = str(path)
    return out


def models_used(models: dict) -> dict[str, dict]:
    """Per fleet model of the evaluation (``fleet fraction <f>``, or an attribution baseline's
    name): its path and what it was fitted on (its fit record)."""
    out = {}
    for name, model_dir in sorted(models.items(), key=lambda kv: str(kv[0])):
        if model_dir:
            path = Path(model_dir)
            record = fit_record(path if path.is_dir() else path.parent)
            label = f"fleet fraction {name:g}" if isinstance(name, float) else str(name)
            out[label] = {
                "model_dir": model_dir,
                "n_experiences": record.get("n_experiences"),
                "experiences_hash": record.get("experiences_hash"),
            }
    return out


def _prefixed(summary: dict) -> dict:
    """The positive-control tests under ``<test_set>.control``, the variants' under
    ``<test_set>.variant`` and the attribution rows' under ``<test_set>.attribution`` (MLflow
    metric names)."""
    return {
        **{f"{ts}.control": tests for ts, tests in summary.get("controls", {}).items()},
        **{f"{ts}.variant": tests for ts, tests in summary.get("variants", {}).items()},
        **{f"{ts}.attribution": tests for ts, tests in summary.get("attribution", {}).items()},
    }


@flow(name="evaluate", log_prints=True)
def evaluate(
    cfg: ExperimentConfig,
    fleet: FleetArtifact,
    clusters: ClusterArtifact,
    test_conditions: str | None = None,
    out_dir: str | None = None,
    dask_address: str | None = None,
    parent_run_id: str | None = None,
) -> EvaluationArtifact:
    """Stage 6: every method of ``evaluation.methods`` adapts on the same test cases (seen
    situations and novel conditions, the same targets and planner seeds); paired tests, the
    positive controls, plots and ``summary.json`` / ``results.md`` in the output directory."""
    cases = evaluation_cases(cfg, test_conditions)
    methods = list(cfg.evaluation.methods)
    key = task_key(
        write_report,
        fleet.context,
        clusters,
        cases,
        methods,
        cfg.section_hash(
            "seed",
            "deployment_seed",
            "sim",
            "conditions",
            "reality",
            "arena",
            "mcts",
            "evaluation",
        ),
    )
    base = Path(out_dir) if out_dir else cfg.stage_dir("evaluation", key)
    files = EvaluationFiles(base)
    with mlflow_run(
        cfg, "evaluate", parent_run_id, sections=("evaluation", "arena", "mcts")
    ) as run:
        setup, jobs = evaluation_jobs(cfg, fleet, clusters, cases, methods, dask_address)
        batches = []
        for batch_jobs in jobs:
            runs = cfg.stage_dir("runs", task_key(run_robot_batch, batch_jobs) + ".parquet")
            batches.append(run_robot_batch.submit(batch_jobs, runs, cfg.workers, dask_address))
        actions = pd.concat([pd.read_parquet(b.result()) for b in batches], ignore_index=True)
        actions = left_out_rows(actions)
        write_parquet(actions, files.actions)
        write_parquet(cases, files.cases)
        summary = report_with_provenance(cfg, setup, base)
        log_evaluation(run, cfg, base, summary, methods)
    print(files.results.read_text())
    reproduction = compare_with_committed(summary, cfg.name)
    print(reproduction.line)
    return EvaluationArtifact(base, summary, reproduction.verdict, reproduction.line)


def evaluation_jobs(
    cfg: ExperimentConfig,
    fleet: FleetArtifact,
    clusters: ClusterArtifact,
    cases: pd.DataFrame,
    methods: list[str],
    dask_address: str | None,
) -> tuple[CaseSetup, list[list]]:
    """The priors every method needs (oracle tables, fraction, baseline and left-out models)
    and each case's robot jobs. The oracle tables' rollouts (on the workers) run while the
    models are fitted (here, one core)."""
    ev = cfg.evaluation
    settings, task, mcts = cfg.sim.settings(), TaskSettings.from_config(cfg.arena), cfg.mcts
    reality = cfg.reality.deployed()
    robot = case_robots(cfg, cases)
    rep = fleet.repertoire
    pending = submit_oracle_tables(
        cfg, rep, list(dict.fromkeys(robot.values())), methods, dask_address
    )
    fleet_methods = methods_where(lambda s: s.fleet_model, methods)
    setup = CaseSetup(
        methods,
        str(fleet.context.path),
        settings,
        task,
        mcts.model_dump(),
        fraction_models(cfg, fleet, clusters) if fleet_methods else {},
        ev.collab_fractions,
        ev.planner_seeds,
        reality,
        cfg.deployment_stage_seed,
        fleet_baselines(cfg, fleet, clusters, methods),
        left_out_models(cfg, fleet, cases) if ev.left_out and fleet_methods else {},
        ev.probe_policies,
    )
    oracles = oracle_priors(cfg, rep, pending)
    # The probe sets' reference: each test robot's oracle table (issue #22).
    probes = oracles.get(OracleTable.RESET, {}) if ev.probe_policies else {}
    oracle_methods = methods_where(lambda s: s.oracle is not None, methods)
    jobs = [
        case_jobs(
            case,
            setup,
            {m: oracles[method_spec(m).oracle][robot[case.case]] for m in oracle_methods},
            probes.get(robot[case.case]),
        )
        for case in cases.itertuples()
    ]
    return setup, jobs


def report_with_provenance(cfg: ExperimentConfig, setup: CaseSetup, base: Path) -> dict:
    """The report of the actions in ``base`` (each method in its registry family) with the
    provenance of the run and of every model used."""
    ev = cfg.evaluation
    methods = setup.methods
    files = EvaluationFiles(base)
    summary = write_report(
        files.actions,
        cfg.arena,
        list(methods_where(lambda s: not s.fleet_model and s.row is Row.MAIN, methods)),
        ev.bootstrap,
        cfg.deployment_stage_seed,
        base,
        methods_where(lambda s: s.fleet_model and s.row is Row.VARIANT, methods),
        methods_where(lambda s: s.row is Row.ATTRIBUTION, methods),
        ev.primary_pairs(),
    )
    used = {
        **models_used(setup.models),
        **models_used(setup.baseline_paths),
        **models_used({f"left out: {s}": d for s, d in setup.left_out_models.items()}),
    }
    summary = {**summary, "provenance": provenance(cfg, used)}
    write_json(summary, files.summary)
    results_md = files.results.read_text() + "\n" + provenance_markdown(summary["provenance"])
    write_text(results_md, files.results)
    return summary


def log_evaluation(run, cfg: ExperimentConfig, base: Path, summary: dict, methods) -> None:
    """The evaluation's files, per-method child runs, tests and provenance in MLflow."""
    for path in EvaluationFiles(base).logged():
        run.artifact(path)
    for png in sorted(base.glob("*.png")):
        run.artifact(png, "plots")
    for method in methods:
        with mlflow_run(cfg, f"method={method}", run.run_id) as child:
            child.params({"method": method})
            for test_set, per_method in summary["methods"].items():
                child.metrics(
                    {f"{test_set}.{m}": per_method.get(method, {}).get(m) for m in METRICS}
                )
            for test_set, per_method in summary.get("probe", {}).items():
                child.metrics(
                    {
                        f"{test_set}.{col}": e.get("mean")
                        for col, e in per_method.get(method, {}).items()
                    }
                )
    for test_set, tests in {**summary["tests"], **_prefixed(summary)}.items():
        for name, per_metric in tests.items():
            run.metrics(
                {
                    f"{test_set}.{name}.{m}.p": (t or {}).get("p_value")
                    for m, t in per_metric.items()
                }
            )
    for test_set, family in summary.get("primary", {}).items():
        run.metrics(
            {
                f"{test_set}.primary.{name}.{key}": t.get(key)
                for name, t in family.items()
                for key in ("mean_difference", "p_value", "p_holm")
            }
        )
    prov = summary["provenance"]
    run.tags({k: v for k, v in prov.items() if k not in ("models", "machine")})
    run.tags(
        {f"machine.{k}": v for k, v in prov["machine"].items() if isinstance(v, str | int | float)}
    )
    for name, m in prov.get("models", {}).items():
        run.tags(
            {
                f"model.{name}.n_experiences": m["n_experiences"],
                f"model.{name}.experiences_hash": m["experiences_hash"],
            }
        )
