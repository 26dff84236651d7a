"""Stage 6: every method on the same held-out test cases; paired statistics and plots.

Test cases are (a) new draws of the fleet's hidden situations and (b) novel conditions that no
fleet robot saw. Every method faces the same conditions, targets and seeds.
"""

from __future__ import annotations

from pathlib import Path

import pandas as pd
from prefect import flow

from clusterte.config import load_config
from clusterte.fleet import RobotJob
from clusterte.sim.conditions import ConditionSpec, load_condition_list
from flows.tracking import mlflow_run
from tasks.adapt import mcts_settings, outputs_dir, run_robot_batch, task_settings
from tasks.common import content_key, write_parquet
from tasks.conditions import evaluate_condition
from tasks.evaluate import fraction_model, oracle_outcomes, write_report

TEST_STREAM = 20
METRICS = (
    "actions_per_target",
    "success_rate",
    "capability_recovered",
    "collisions",
    "prediction_error",
)


def test_cases(cfg, test_conditions: str | None) -> pd.DataFrame:
    world = cfg.world_distribution()
    rows = []
    for k in range(cfg.evaluation.n_seen):
        src, spec = world.draw(cfg.seed, TEST_STREAM, k)
        rows.append(
            {
                "case": f"seen-{k:03d}",
                "test_set": "seen",
                "condition": world.names[src],
                "spec": spec.model_dump_json(),
            }
        )
    novel = load_condition_list(test_conditions) if test_conditions else cfg.novel_conditions()
    for i, spec in enumerate(novel):
        for s in range(cfg.evaluation.novel_seeds):
            rows.append(
                {
                    "case": f"novel-{i:02d}-{s}",
                    "test_set": "novel",
                    "condition": spec.name,
                    "spec": spec.model_dump_json(),
                }
            )
    cases = pd.DataFrame(rows)
    cases["seed"] = [cfg.seed * 1_000_003 + 7919 * (i + 1) for i in range(len(cases))]
    return cases


@flow(name="evaluate", log_prints=True)
def evaluate(
    config_path: str,
    repertoire: dict,
    fleet: dict,
    clusters: dict,
    test_conditions: str | None = None,
    out_dir: str | None = None,
    dask_address: str | None = None,
    parent_run_id: str | None = None,
) -> dict:
    cfg = load_config(config_path)
    cases = test_cases(cfg, test_conditions)
    methods = list(cfg.evaluation.methods)
    settings, tsk, mcts = cfg.sim.settings(), task_settings(cfg), mcts_settings(cfg)
    sim_key = cfg.section_hash("sim")
    rep_id = repertoire["repertoire_id"]
    key = content_key(
        fleet["context"],
        clusters["model_dir"],
        cases.to_dict("list"),
        methods,
        cfg.section_hash("seed", "sim", "arena", "mcts", "evaluation"),
    )
    base = Path(out_dir) if out_dir else outputs_dir(cfg, "evaluation", key)
    with mlflow_run(
        cfg, "evaluate", parent_run_id, sections=("evaluation", "arena", "mcts")
    ) as run:
        oracle = {}
        if "oracle" in methods:
            futures = {}
            for spec_json in cases["spec"].unique():
                ck = content_key(sim_key, rep_id, spec_json)
                path = str(outputs_dir(cfg, "conditions", rep_id, f"{ck}.parquet"))
                futures[spec_json] = (
                    ck,
                    evaluate_condition.submit(
                        config_path,
                        sim_key,
                        repertoire["repertoire"],
                        rep_id,
                        spec_json,
                        path,
                        dask_address,
                    ),
                )
            for spec_json, (ck, fut) in futures.items():
                oracle[spec_json] = oracle_outcomes(
                    fut.result(), str(outputs_dir(cfg, "oracle", rep_id, f"{ck}.npy"))
                )
        models = {1.0: clusters["model_dir"]}
        models_root = Path(clusters["model_dir"]).parent
        for f in cfg.evaluation.collab_fractions:
            if f < 1.0 and "proposed" in methods:
                models[f] = fraction_model(
                    config_path,
                    fleet["archive"],
                    rep_id,
                    fleet["n_policies"],
                    fleet["context"],
                    f,
                    str(models_root / f"fraction-{f:.2f}-{Path(clusters['model_dir']).name}"),
                )

        def job(case, method, test_set, spec_json, fraction=1.0):
            tags = (
                ("test_set", test_set),
                ("condition", case.condition if test_set != "reference" else "intact"),
                ("case", case.case),
                ("fleet_fraction", f"{fraction:.2f}"),
            )
            return RobotJob(
                f"test-{case.case}",
                f"{case.case}-{method}-{fraction:.2f}",
                spec_json,
                int(case.seed),
                method,
                fleet["context"],
                settings,
                tsk,
                mcts,
                models.get(fraction) if method == "proposed" else None,
                oracle.get(spec_json) if method == "oracle" else None,
                tags,
            )

        intact = ConditionSpec().model_dump_json()
        batches = []
        for case in cases.itertuples():
            jobs = [job(case, m, case.test_set, case.spec) for m in methods]
            jobs.append(job(case, "no_adapt", "reference", intact))
            if case.test_set == "seen" and "proposed" in methods:
                jobs += [
                    job(case, "proposed", "seen", case.spec, f)
                    for f in cfg.evaluation.collab_fractions
                    if f < 1.0
                ]
            batches.append(
                run_robot_batch.submit(
                    config_path,
                    content_key(
                        fleet["context"],
                        clusters["model_dir"],
                        case._asdict(),
                        methods,
                        cfg.evaluation.collab_fractions,
                        cfg.section_hash("seed", "sim", "arena", "mcts"),
                    ),
                    jobs,
                    str(base / "runs" / f"{case.case}.parquet"),
                    dask_address,
                )
            )
        actions = pd.concat([pd.read_parquet(b.result()) for b in batches], ignore_index=True)
        write_parquet(actions, base / "actions.parquet")
        write_parquet(cases, base / "cases.parquet")
        baselines = [m for m in methods if m != "proposed"]
        summary = write_report(
            str(base / "actions.parquet"),
            cfg.arena.n_targets,
            cfg.arena.max_actions_per_target,
            baselines,
            list(cfg.arena.bounds),
            cfg.evaluation.bootstrap,
            cfg.seed,
            str(base),
        )
        for name in (
            "summary.json",
            "results.md",
            "actions.parquet",
            "episodes.parquet",
            "cases.parquet",
        ):
            run.artifact(base / name)
        for png in sorted(base.glob("*.png")):
            run.artifact(png, "plots")
        for method in methods:
            with mlflow_run(cfg, f"method={method}", run.run_id) as child:
                child.params({"method": method})
                for test_set, per_method in summary["methods"].items():
                    child.metrics(
                        {f"{test_set}.{m}": per_method.get(method, {}).get(m) for m in METRICS}
                    )
        for test_set, tests in summary["tests"].items():
            for name, per_metric in tests.items():
                run.metrics(
                    {
                        f"{test_set}.{name}.{m}.p": (t or {}).get("p_value")
                        for m, t in per_metric.items()
                    }
                )
    print((base / "results.md").read_text())
    return {"summary": summary, "out_dir": str(base)}
