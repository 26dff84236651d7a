"""Stage 3: the SVD basis of outcome shifts, scored on held-out conditions."""

from __future__ import annotations

from prefect import flow

from clusterte.config import ExperimentConfig
from flows.tracking import mlflow_run
from tasks.artifacts import BASIS_ARRAYS, STAGE_SUMMARY, BasisArtifact, ConditionOutcomes
from tasks.basis import fit_basis_task
from tasks.caching import task_key


@flow(name="fit-basis", log_prints=True)
def build_basis(
    cfg: ExperimentConfig, conditions: ConditionOutcomes, parent_run_id: str | None = None
) -> BasisArtifact:
    """Stage 3: the SVD basis of the outcome shifts of the simulated training conditions (its
    rank by explained variance or ``basis.rank``), scored on the held-out conditions."""
    out = cfg.stage_dir("basis", task_key(fit_basis_task, conditions, cfg.basis))
    with mlflow_run(cfg, "basis", parent_run_id, sections=("basis",)) as run:
        basis = fit_basis_task(conditions, cfg.basis, out)
        s = basis.summary
        run.metrics({"rank": s["rank"], "missing_fraction": s["missing_fraction"]})
        run.metrics({f"explained_variance.{d}": v for d, v in s["explained_variance"].items()})
        run.metrics(
            {f"heldout_error_at_rank.{d}": v for d, v in s.get("heldout_error_at_rank", {}).items()}
        )
        for r, row in enumerate(s.get("heldout_error_curve", [])):
            run.metrics(
                {
                    "heldout_error.dx": row[0],
                    "heldout_error.dy": row[1],
                    "heldout_error.dyaw": row[2],
                },
                step=r,
            )
        for name in (BASIS_ARRAYS, "scree.png", "heldout_error.parquet", STAGE_SUMMARY):
            run.artifact(out / name)
    print(
        f"basis rank {s['rank']}, held-out relative error at r: {s.get('heldout_error_at_rank')} (r = 0 gives 1.0)"
    )
    return basis
