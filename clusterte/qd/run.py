"""Driving a MAP-Elites run to its budget with periodic checkpoints (resumable)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from clusterte.qd.map_elites import MapElites, QDStats, random_search_archive
from clusterte.seeding import random_search_rng

Evaluate = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]  # params -> outcomes, flags


def new_run(rep, seed: int) -> MapElites:
    return MapElites(
        niches=rep.niches,
        bounds=tuple(tuple(b) for b in rep.descriptor_bounds),
        seed=seed,
        batch_size=rep.batch_size,
        initial_random=rep.initial_random,
        sigma_iso=rep.sigma_iso,
        sigma_line=rep.sigma_line,
        cvt_samples=rep.cvt_samples,
    )


def evolve(
    rep,
    seed: int,
    evaluate: Evaluate,
    checkpoint: Path | None = None,
    on_batch: Callable[[MapElites, QDStats], None] | None = None,
) -> MapElites:
    """Run 1 random batch + ``rep.batches`` emitter batches, resuming from ``checkpoint``."""
    me = (
        MapElites.load(checkpoint)
        if checkpoint is not None and Path(checkpoint).exists()
        else new_run(rep, seed)
    )
    total = 1 + rep.batches
    while me.batches_done < total:
        params = me.ask()
        outcomes, flags = evaluate(params)
        stats = me.tell(outcomes, flags)
        if on_batch is not None:
            on_batch(me, stats)
        if checkpoint is not None and (
            me.batches_done % rep.checkpoint_every == 0 or me.batches_done == total
        ):
            me.save(checkpoint)
    return me


def random_search(rep, seed: int, budget: int, evaluate: Evaluate) -> dict:
    """Uniform random policies at MAP-Elites' budget, in the same archive: its baseline."""
    params = random_search_rng(seed).random((budget, 36))
    outcomes, flags = evaluate(params)
    archive = random_search_archive(
        outcomes, flags, params, rep.niches, rep.descriptor_bounds, seed, rep.cvt_samples
    )
    s = archive.stats
    return {
        "evaluations": budget,
        "coverage": float(s.coverage),
        "qd_score": float(s.qd_score) if s.num_elites else 0.0,
        "best_fitness": float(s.obj_max) if s.num_elites else float("nan"),
        "n_elites": int(s.num_elites),
    }
