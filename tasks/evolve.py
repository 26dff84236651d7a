"""Tasks of the repertoire stage: MAP-Elites (checkpointed) and its random-search baseline."""

from __future__ import annotations

import hashlib
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
from prefect import get_run_logger, task
from prefect.cache_policies import INPUTS, TASK_SOURCE
from tqdm import tqdm

from clusterte.config import load_config
from clusterte.qd.plots import archive_heatmap, qd_curves
from clusterte.qd.run import evolve, random_search
from clusterte.sim.conditions import ConditionSpec
from clusterte.sim.evaluator import evaluate_batch
from tasks.common import save_figure, write_json, write_parquet

CACHE = INPUTS - "dask_address" - "config_path" + TASK_SOURCE


def repertoire_id(df: pd.DataFrame) -> str:
    """Content hash of the policies and their intact outcomes."""
    cols = [c for c in df.columns if c.startswith("p")] + ["dx", "dy", "dyaw"]
    return hashlib.sha256(
        np.ascontiguousarray(df[cols].to_numpy(np.float64)).tobytes()
    ).hexdigest()[:16]


def intact_evaluator(cfg, dask_address: str | None):
    settings = cfg.sim.settings()

    def evaluate(params: np.ndarray):
        r = evaluate_batch(
            params, ConditionSpec(), settings, workers=cfg.workers, dask_address=dask_address
        )
        return r.outcomes, np.stack([r.flipped, r.body_contact, r.nonfinite], axis=1)

    return evaluate


@task(name="map-elites", cache_policy=CACHE, persist_result=True)
def run_map_elites(
    config_path: str, key: str, out_dir: str, dask_address: str | None = None
) -> dict:
    """Evolve the repertoire; resumes from ``out_dir/checkpoint.pkl`` if a run was killed."""
    cfg = load_config(config_path)
    out = Path(out_dir)
    logger = get_run_logger()
    evaluate = intact_evaluator(cfg, dask_address)
    total = 1 + cfg.repertoire.batches
    bar = tqdm(total=total, desc="MAP-Elites batches", disable=not sys.stderr.isatty())
    clock = {"t": time.perf_counter(), "evals": 0}

    def on_batch(me, stats):
        now = time.perf_counter()
        me.history[-1]["evals_per_second"] = (stats.evaluations - clock["evals"]) / max(
            now - clock["t"], 1e-9
        )
        clock.update(t=now, evals=stats.evaluations)
        bar.update(1)
        logger.info(
            "batch %d/%d: %d evals, coverage %.3f, QD score %.1f, best %.3f",
            me.batches_done,
            total,
            stats.evaluations,
            stats.coverage,
            stats.qd_score,
            stats.best_fitness,
        )

    me = evolve(cfg.repertoire, cfg.seed, evaluate, out / "checkpoint.pkl", on_batch)
    bar.close()
    df = me.repertoire()
    history = pd.DataFrame(me.history)
    write_parquet(df, out / "repertoire.parquet")
    write_parquet(history, out / "history.parquet")
    save_figure(
        archive_heatmap(
            df,
            me.archive.centroids,
            cfg.repertoire.descriptor_bounds,
            f"{cfg.name}: {len(df)} elites",
        ),
        out / "archive_heatmap.png",
    )
    summary = {
        "repertoire": str(out / "repertoire.parquet"),
        "repertoire_id": repertoire_id(df),
        "n_policies": len(df),
        "final": me.history[-1],
        "history": me.history,
        "out_dir": str(out),
        "descriptor_reach": [float(np.abs(df["dx"]).max()), float(np.abs(df["dy"]).max())],
    }
    write_json(summary, out / "summary.json")
    return summary


@task(name="random-search", cache_policy=CACHE, persist_result=True)
def run_random_search(
    config_path: str, key: str, out_dir: str, budget: int, dask_address: str | None = None
) -> dict:
    """Uniform random policies at the same budget, in the same archive."""
    cfg = load_config(config_path)
    get_run_logger().info("random search: %d evaluations", budget)
    result = random_search(cfg.repertoire, cfg.seed, budget, intact_evaluator(cfg, dask_address))
    write_json(result, Path(out_dir) / "random_search.json")
    return result


@task(name="qd-curves")
def plot_qd_curves(history: list[dict], random: dict, out_dir: str) -> str:
    return str(
        save_figure(qd_curves(pd.DataFrame(history), random), Path(out_dir) / "qd_curves.png")
    )
