"""Stage 1: evolve the repertoire with MAP-Elites, beside random search at the same budget."""

from __future__ import annotations

from pathlib import Path

from prefect import flow

from clusterte.config import load_config
from flows.tracking import mlflow_run
from tasks.common import content_key
from tasks.evolve import plot_qd_curves, run_map_elites, run_random_search


def repertoire_key(cfg) -> str:
    return content_key(cfg.section_hash("seed", "sim", "repertoire"))


@flow(name="evolve-repertoire", log_prints=True)
def evolve_repertoire(
    config_path: str, dask_address: str | None = None, parent_run_id: str | None = None
) -> dict:
    cfg = load_config(config_path)
    key = repertoire_key(cfg)
    out = Path(cfg.output_dir) / "repertoire" / key
    with mlflow_run(cfg, "evolve", parent_run_id, sections=("seed", "sim", "repertoire")) as run:
        result = run_map_elites(config_path, key, str(out), dask_address)
        budget = result["final"]["evaluations"]
        random = run_random_search(config_path, key, str(out), budget, dask_address)
        curves = plot_qd_curves(result["history"], random, str(out))
        for step, h in enumerate(result["history"]):
            run.metrics(
                {
                    k: h[k]
                    for k in ("coverage", "qd_score", "best_fitness", "evals_per_second")
                    if k in h
                },
                step=step,
            )
        run.metrics({f"random_{k}": v for k, v in random.items()})
        run.metrics(
            {
                "n_policies": result["n_policies"],
                "reach_dx": result["descriptor_reach"][0],
                "reach_dy": result["descriptor_reach"][1],
            }
        )
        run.tags({"repertoire_id": result["repertoire_id"]})
        for name in (
            "repertoire.parquet",
            "archive_heatmap.png",
            "history.parquet",
            "random_search.json",
        ):
            run.artifact(out / name)
        run.artifact(curves)
    print(
        f"repertoire {result['repertoire_id']}: {result['n_policies']} policies, coverage "
        f"{result['final']['coverage']:.3f} (random search {random['coverage']:.3f}), QD score "
        f"{result['final']['qd_score']:.1f} (random search {random['qd_score']:.1f})"
    )
    return {**result, "random_search": random, "key": key}
