"""Tasks of the repertoire stage: MAP-Elites (checkpointed) and its random-search baseline."""

from __future__ import annotations

import hashlib
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd
from prefect import get_run_logger, task
from tqdm import tqdm

from clusterte.qd.plots import archive_heatmap, qd_curves
from clusterte.qd.run import evolve, random_search
from clusterte.sim.conditions import ConditionSpec
from clusterte.sim.evaluator import evaluate_batch
from clusterte.sim.world import SimSettings
from tasks.artifacts import RANDOM_SEARCH, REPERTOIRE_TABLE, STAGE_SUMMARY, Repertoire
from tasks.caching import STAGE_CACHE
from tasks.common import save_figure, write_json, write_parquet

if TYPE_CHECKING:
    from clusterte.config import RepertoireConfig


def repertoire_id(df: pd.DataFrame) -> str:
    """Content hash of the policies and their intact outcomes."""
    cols = [c for c in df.columns if c.startswith("p")] + ["dx", "dy", "dyaw"]
    return hashlib.sha256(
        np.ascontiguousarray(df[cols].to_numpy(np.float64)).tobytes()
    ).hexdigest()[:16]


def intact_evaluator(settings: SimSettings, workers: int, dask_address: str | None):
    def evaluate(params: np.ndarray):
        r = evaluate_batch(
            params, ConditionSpec(), settings, workers=workers, dask_address=dask_address
        )
        return r.outcomes, np.stack([r.flipped, r.body_contact, r.nonfinite], axis=1)

    return evaluate


@task(name="map-elites", cache_policy=STAGE_CACHE, persist_result=True)
def run_map_elites(
    repertoire: RepertoireConfig,
    sim: SimSettings,
    seed: int,
    out_dir: Path,
    title: str,
    workers: int = 1,
    dask_address: str | None = None,
) -> Repertoire:
    """Evolve the repertoire; resumes from ``out_dir/checkpoint.pkl`` if a run was killed."""
    out = Path(out_dir)
    logger = get_run_logger()
    evaluate = intact_evaluator(sim, workers, dask_address)
    total = 1 + repertoire.batches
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

    me = evolve(repertoire, seed, evaluate, out / "checkpoint.pkl", on_batch)
    bar.close()
    df = me.repertoire()
    write_parquet(df, out / REPERTOIRE_TABLE)
    write_parquet(pd.DataFrame(me.history), out / "history.parquet")
    save_figure(
        archive_heatmap(
            df, me.archive.centroids, repertoire.descriptor_bounds, f"{title}: {len(df)} elites"
        ),
        out / "archive_heatmap.png",
    )
    result = Repertoire(
        root=out,
        key=out.name,
        repertoire_id=repertoire_id(df),
        n_policies=len(df),
        reach=(float(np.abs(df["dx"]).max()), float(np.abs(df["dy"]).max())),
        history=tuple(me.history),
    )
    write_json(
        {
            "repertoire": str(result.table),
            "repertoire_id": result.repertoire_id,
            "n_policies": result.n_policies,
            "final": result.final,
            "history": list(result.history),
            "out_dir": str(out),
            "descriptor_reach": list(result.reach),
        },
        out / STAGE_SUMMARY,
    )
    return result


@task(name="random-search", cache_policy=STAGE_CACHE, persist_result=True)
def run_random_search(
    repertoire: RepertoireConfig,
    sim: SimSettings,
    seed: int,
    budget: int,
    out_dir: Path,
    workers: int = 1,
    dask_address: str | None = None,
) -> dict:
    """Uniform random policies at the same budget, in the same archive."""
    get_run_logger().info("random search: %d evaluations", budget)
    result = random_search(repertoire, seed, budget, intact_evaluator(sim, workers, dask_address))
    write_json(result, Path(out_dir) / RANDOM_SEARCH)
    return result


@task(name="qd-curves")
def plot_qd_curves(history: tuple[dict, ...], random: dict | None, out_dir: Path) -> Path:
    return save_figure(
        qd_curves(pd.DataFrame(list(history)), random), Path(out_dir) / "qd_curves.png"
    )
