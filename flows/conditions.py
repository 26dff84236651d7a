"""Stage 2: the repertoire in M sampled conditions (one cached task each), plus held-out ones."""

from __future__ import annotations

from pathlib import Path

import pandas as pd
from prefect import flow

from clusterte.config import load_config
from flows.tracking import mlflow_run
from tasks.common import content_key, write_parquet
from tasks.conditions import evaluate_condition

HELDOUT_STREAM = 1


def sampled_conditions(cfg) -> pd.DataFrame:
    """Train draws (stream 0) and held-out draws (stream 1) of the evaluation distribution."""
    dist = cfg.evaluation_distribution()
    rows = []
    for split, stream, n in (
        ("train", 0, cfg.conditions.n_conditions),
        ("heldout", HELDOUT_STREAM, cfg.conditions.n_heldout),
    ):
        for k, (src, spec) in enumerate(
            dist.sample(n, cfg.seed, stream, stratified=cfg.conditions.sampling == "stratified")
        ):
            rows.append(
                {
                    "condition_id": f"{split}-{k:03d}",
                    "split": split,
                    "source": dist.names[src],
                    "name": spec.name,
                    "spec": spec.model_dump_json(),
                }
            )
    return pd.DataFrame(rows)


@flow(name="evaluate-conditions", log_prints=True)
def evaluate_conditions(
    config_path: str,
    repertoire: dict,
    dask_address: str | None = None,
    parent_run_id: str | None = None,
) -> dict:
    cfg = load_config(config_path)
    conds = sampled_conditions(cfg)
    sim_key = cfg.section_hash("sim")
    base = Path(cfg.output_dir) / "conditions" / repertoire["repertoire_id"]
    with mlflow_run(cfg, "conditions", parent_run_id, sections=("sim", "conditions")) as run:
        futures = []
        for row in conds.itertuples():
            key = content_key(sim_key, repertoire["repertoire_id"], row.spec)
            futures.append(
                evaluate_condition.submit(
                    config_path,
                    sim_key,
                    repertoire["repertoire"],
                    repertoire["repertoire_id"],
                    row.spec,
                    str(base / f"{key}.parquet"),
                    dask_address,
                )
            )
        parts = []
        for row, fut in zip(conds.itertuples(), futures, strict=True):
            part = pd.read_parquet(fut.result())
            part.insert(0, "condition_id", row.condition_id)
            parts.append(part)
        table = pd.concat(parts, ignore_index=True)
        key = content_key(sim_key, repertoire["repertoire_id"], conds["spec"].tolist())
        out = base / key
        write_parquet(table, out / "outcomes.parquet")
        write_parquet(conds, out / "conditions.parquet")
        intact = pd.read_parquet(repertoire["repertoire"])[["dx", "dy", "dyaw"]].to_numpy()
        stats = []
        for row, part in zip(conds.itertuples(), parts, strict=True):  # parts are in policy order
            ok = ~(part["flipped"] | part["nonfinite"]).to_numpy()
            shift = (part[["dx", "dy"]].to_numpy() - intact[:, :2])[ok]
            dist_change = float(
                ((part[["dx", "dy"]].to_numpy()[ok] ** 2).sum(1) ** 0.5).mean()
                - ((intact[ok, :2] ** 2).sum(1) ** 0.5).mean()
            )
            stats.append(
                {
                    "condition_id": row.condition_id,
                    "name": row.name,
                    "split": row.split,
                    "mean_shift": float((shift**2).sum(1).mean() ** 0.5),
                    "mean_displacement_change": dist_change,
                    "invalid_fraction": float(1 - ok.mean()),
                }
            )
            run.metrics(
                {
                    f"displacement_change.{row.condition_id}": dist_change,
                    f"invalid_fraction.{row.condition_id}": float(1 - ok.mean()),
                }
            )
        write_parquet(pd.DataFrame(stats), out / "condition_stats.parquet")
        for name in ("outcomes.parquet", "conditions.parquet", "condition_stats.parquet"):
            run.artifact(out / name)
    print(pd.DataFrame(stats).to_string(index=False))
    return {
        "outcomes": str(out / "outcomes.parquet"),
        "conditions": str(out / "conditions.parquet"),
        "key": key,
        "repertoire": repertoire["repertoire"],
    }
