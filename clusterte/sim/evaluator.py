"""Batch evaluation of many policies under one condition, from a reset, in parallel.

Workers keep their pybullet world between jobs (one per condition body), and every rollout
starts from the same restored snapshot, so results are bit-identical for any worker count and
job order. Two backends: a local process pool, or an existing ``dask.distributed`` cluster.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing as mp
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from clusterte.sim.conditions import ConditionSpec
from clusterte.sim.world import HexapodWorld, SimSettings


@dataclass
class BatchResult:
    """Outcomes of N policies: ``outcomes`` (N, 3) and boolean flags (N,)."""

    outcomes: np.ndarray
    flipped: np.ndarray
    body_contact: np.ndarray
    nonfinite: np.ndarray

    @property
    def valid(self) -> np.ndarray:
        return ~(self.flipped | self.nonfinite)

    @classmethod
    def concat(cls, parts: list[BatchResult]) -> BatchResult:
        if not parts:
            return cls(np.zeros((0, 3)), *(np.zeros(0, bool) for _ in range(3)))
        return cls(
            *(
                np.concatenate([getattr(p, f) for p in parts])
                for f in ("outcomes", "flipped", "body_contact", "nonfinite")
            )
        )


_WORLDS: dict[tuple, HexapodWorld] = {}


def _world_for(spec: ConditionSpec, settings: SimSettings) -> HexapodWorld:
    key = (settings, spec.model_key(), spec.slope_deg)
    world = _WORLDS.get(key)
    if world is None:
        if len(_WORLDS) >= 8:  # bound memory of long-lived workers
            _WORLDS.pop(next(iter(_WORLDS))).close()
        world = _WORLDS[key] = HexapodWorld(spec, settings)
    else:
        world.set_condition(spec)
    return world


def evaluate_chunk(spec_json: str, settings: SimSettings, params: np.ndarray) -> BatchResult:
    """Worker entry point: evaluate ``params`` (n, 36) from a reset under one condition."""
    world = _world_for(ConditionSpec.model_validate_json(spec_json), settings)
    rolls = [world.rollout_from_reset(p) for p in np.asarray(params, dtype=float)]
    return BatchResult(
        outcomes=np.array([[r.dx, r.dy, r.dyaw] for r in rolls]).reshape(-1, 3),
        flipped=np.array([r.flipped for r in rolls], bool),
        body_contact=np.array([r.body_contact for r in rolls], bool),
        nonfinite=np.array([r.nonfinite for r in rolls], bool),
    )


_POOLS: dict[int, cf.ProcessPoolExecutor] = {}


def process_pool(workers: int) -> cf.ProcessPoolExecutor:
    """A persistent spawn-based pool (fork is unsafe under Prefect's worker threads)."""
    pool = _POOLS.get(workers)
    if pool is None:
        pool = _POOLS[workers] = cf.ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"))
    return pool


def shutdown_pools() -> None:
    for pool in _POOLS.values():
        pool.shutdown(cancel_futures=True)
    _POOLS.clear()


def _chunks(n: int, size: int) -> list[slice]:
    return [slice(i, min(i + size, n)) for i in range(0, n, size)]


def evaluate_batch(
    params: np.ndarray,
    spec: ConditionSpec,
    settings: SimSettings,
    workers: int = 1,
    chunk_size: int = 8,
    dask_address: str | None = None,
    progress: Callable[[int], None] | None = None,
) -> BatchResult:
    """Evaluate every row of ``params`` (N, 36) under ``spec``; results in row order.

    ``workers == 1`` runs in this process; otherwise a local process pool, or the Dask cluster
    at ``dask_address`` when given. ``progress`` is called with the number of rows finished.
    """
    params = np.asarray(params, dtype=float)
    if params.ndim != 2 or params.shape[1] != 36:
        raise ValueError(f"params must have shape (N, 36), got {params.shape}")
    spec_json = spec.model_dump_json()
    slices = _chunks(len(params), chunk_size)
    if dask_address is None and workers <= 1:
        parts = []
        for sl in slices:
            parts.append(evaluate_chunk(spec_json, settings, params[sl]))
            if progress:
                progress(sl.stop - sl.start)
        return BatchResult.concat(parts)
    if dask_address is not None:
        from distributed import Client

        client = Client(dask_address, set_as_default=False)
        try:
            futures = [
                client.submit(evaluate_chunk, spec_json, settings, params[sl], pure=False)
                for sl in slices
            ]
            parts = client.gather(futures)
        finally:
            client.close()
        if progress:
            progress(len(params))
        return BatchResult.concat(parts)
    pool = process_pool(workers)
    futures = {
        pool.submit(evaluate_chunk, spec_json, settings, params[sl]): i
        for i, sl in enumerate(slices)
    }
    parts: list[BatchResult | None] = [None] * len(slices)
    for fut in cf.as_completed(futures):
        i = futures[fut]
        parts[i] = fut.result()
        if progress:
            progress(slices[i].stop - slices[i].start)
    return BatchResult.concat([p for p in parts if p is not None])
