"""Stage 3: the SVD basis of outcome shifts, scored on held-out conditions."""

from __future__ import annotations

from pathlib import Path

from prefect import flow

from clusterte.config import load_config
from flows.tracking import mlflow_run
from tasks.common import content_key
from tasks.conditions import fit_basis_task


@flow(name="fit-basis", log_prints=True)
def build_basis(config_path: str, conditions: dict, parent_run_id: str | None = None) -> dict:
    cfg = load_config(config_path)
    key = content_key(conditions["key"], cfg.section_hash("basis"))
    out = Path(cfg.output_dir) / "basis" / key
    with mlflow_run(cfg, "basis", parent_run_id, sections=("basis",)) as run:
        s = fit_basis_task(
            conditions["outcomes"],
            conditions["conditions"],
            conditions["repertoire"],
            cfg.basis.rank,
            cfg.basis.explained_variance,
            str(out),
        )
        run.metrics({"rank": s["rank"], "invalid_fraction": s["invalid_fraction"]})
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
        for name in ("basis.npz", "scree.png", "heldout_error.parquet", "summary.json"):
            run.artifact(out / name)
    print(
        f"basis rank {s['rank']}, held-out relative error at r: {s.get('heldout_error_at_rank')} (r = 0 gives 1.0)"
    )
    return {**s, "key": key}
