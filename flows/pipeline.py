"""The whole experiment, top to bottom: every stage is cached, so a rerun only does what changed.

config -> repertoire -> condition outcomes -> basis -> fleet experiences -> clusters -> evaluation
"""

from __future__ import annotations

from prefect import flow

from clusterte.config import load_config
from flows.basis import build_basis
from flows.conditions import evaluate_conditions
from flows.evaluate import evaluate
from flows.evolve import evolve_repertoire
from flows.fleet import deploy_fleet
from flows.recluster import pointer_path, recluster
from flows.tracking import mlflow_run
from tasks.common import read_json, write_json

STAGES = ("evolve", "conditions", "basis", "fleet", "recluster", "evaluate")


@flow(name="clusterte-pipeline", log_prints=True)
def pipeline(
    config_path: str,
    dask_address: str | None = None,
    until: str = "evaluate",
    test_conditions: str | None = None,
    out_dir: str | None = None,
) -> dict:
    if until not in STAGES:
        raise ValueError(f"unknown stage {until!r}; stages are {', '.join(STAGES)}")
    cfg = load_config(config_path)
    last = STAGES.index(until)
    results: dict = {}
    with mlflow_run(cfg, "pipeline", sections=("seed", "workers")) as run:
        run.tags({"until": until, "runner": "dask" if dask_address else "local"})
        results["repertoire"] = rep = evolve_repertoire(config_path, dask_address, run.run_id)
        if last >= 1:
            results["conditions"] = cond = evaluate_conditions(
                config_path, rep, dask_address, run.run_id
            )
        if last >= 2:
            results["basis"] = basis = build_basis(config_path, cond, run.run_id)
        if last >= 3:
            previous = read_json(pointer_path(cfg)) if pointer_path(cfg).is_file() else {}
            results["fleet"] = fleet = deploy_fleet(
                config_path, rep, cond, basis, None, dask_address, run.run_id
            )
            # Recorded for the scheduled re-clustering deployment, which has no upstream results.
            write_json(
                {**fleet, "model_dir": previous.get("model_dir")}
                if previous.get("archive") == fleet["archive"]
                else fleet,
                pointer_path(cfg),
            )
        if last >= 4:
            results["clusters"] = clusters = recluster(config_path, fleet, run.run_id)
        if last >= 5:
            results["evaluation"] = ev = evaluate(
                config_path,
                rep,
                fleet,
                clusters,
                test_conditions,
                out_dir,
                dask_address,
                run.run_id,
            )
            seen = ev["summary"]["methods"].get("seen", {})
            run.metrics(
                {
                    f"seen.{m}.actions_per_target": v.get("actions_per_target")
                    for m, v in seen.items()
                }
            )
            run.tags({"results_dir": ev["out_dir"]})
    return results
