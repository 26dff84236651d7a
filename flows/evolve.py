"""Stage 1: evolve the repertoire with MAP-Elites, beside random search at the same budget."""

from __future__ import annotations

from prefect import flow

from clusterte.config import ExperimentConfig
from flows.tracking import mlflow_run
from tasks.artifacts import RANDOM_SEARCH, REPERTOIRE_TABLE, Repertoire
from tasks.caching import task_key
from tasks.evolve import plot_qd_curves, run_map_elites, run_random_search


@flow(name="evolve-repertoire", log_prints=True)
def evolve_repertoire(
    cfg: ExperimentConfig, dask_address: str | None = None, parent_run_id: str | None = None
) -> Repertoire:
    """Stage 1: evolve the repertoire of walking policies with MAP-Elites in the design
    simulator (and a random search on the same budget, the QD reference)."""
    sim = cfg.sim.settings()
    # random_search says whether the reference runs, not what MAP-Elites computes
    evolve_cfg = cfg.repertoire.model_copy(update={"random_search": False})
    key = task_key(run_map_elites, cfg.seed, sim, evolve_cfg)
    out = cfg.stage_dir("repertoire", key)
    with mlflow_run(cfg, "evolve", parent_run_id, sections=("seed", "sim", "repertoire")) as run:
        rep = run_map_elites(evolve_cfg, sim, cfg.seed, out, cfg.name, cfg.workers, dask_address)
        random = None
        if cfg.repertoire.random_search:
            budget = rep.final["evaluations"]
            random = run_random_search(
                evolve_cfg, sim, cfg.seed, budget, out, cfg.workers, dask_address
            )
        curves = plot_qd_curves(rep.history, random, out)
        for step, h in enumerate(rep.history):
            run.metrics(
                {
                    k: h[k]
                    for k in ("coverage", "qd_score", "best_fitness", "evals_per_second")
                    if k in h
                },
                step=step,
            )
        if random is not None:
            run.metrics({f"random_{k}": v for k, v in random.items()})
        run.metrics(
            {"n_policies": rep.n_policies, "reach_dx": rep.reach[0], "reach_dy": rep.reach[1]}
        )
        run.tags({"repertoire_id": rep.repertoire_id})
        names = [REPERTOIRE_TABLE, "archive_heatmap.png", "history.parquet"]
        for name in names + ([RANDOM_SEARCH] if random is not None else []):
            run.artifact(out / name)
        run.artifact(curves)
    vs = ""
    if random is not None:
        vs = f" (random search: coverage {random['coverage']:.3f}, QD {random['qd_score']:.1f})"
    print(
        f"repertoire {rep.repertoire_id}: {rep.n_policies} policies, coverage "
        f"{rep.final['coverage']:.3f}, QD score {rep.final['qd_score']:.1f}{vs}"
    )
    return rep
