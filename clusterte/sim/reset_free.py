"""Outcomes measured the way a deployed robot meets them: reset-free, one action after another.

A policy's outcome from a reset (the repertoire's and the condition tables' protocol) is one
sample. In the arena task every action starts where the previous one left the robot (its
pose, its legs, its momentum), so the same policy gives a spread of outcomes. A *chain* runs
policies back to back without a reset, in a random order, as an episode would (a flipped robot
is put back on its feet where it lies); several chains give each policy several reset-free
start states. Their spread is the observation noise an outcome model must assume; their mean
is the outcome the robot should expect (the ``oracle_rf`` prior).

Shapes: ``S`` chains, ``n`` measured policies, ``P = 36`` policy parameters.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from clusterte._angles import wrap_angle
from clusterte.sim.conditions import ConditionSpec
from clusterte.sim.world import HexapodWorld, SimSettings

__all__ = [
    "NOISE_FLOOR",
    "ResetFreeOutcomes",
    "measure_chain",
    "measure_reset_free",
    "noise_policies",
    "run_chain",
]

#: Per-dim floor of a measured noise variance (m^2, m^2, rad^2): a policy that never moves
#: measures zero spread, and a GP with zero noise is singular.
NOISE_FLOOR = (1e-6, 1e-6, 1e-5)


@dataclass(frozen=True)
class ResetFreeOutcomes:
    """Reset-free outcomes of ``n`` policies over ``S`` chains.

    Parameters
    ----------
    policy_ids : int array of shape (n,)
        The measured policies (rows of the repertoire).
    outcomes : array of shape (S, n, 3)
        ``(dx, dy, dyaw)`` of policy ``policy_ids[j]`` in chain ``s``, in the frame of the
        action's start; a flipped action keeps its measured displacement; NaN if non-finite.
    flipped : bool array of shape (S, n)
    """

    policy_ids: np.ndarray
    outcomes: np.ndarray
    flipped: np.ndarray

    @property
    def n_chains(self) -> int:
        return int(self.outcomes.shape[0])

    def mean(self) -> np.ndarray:
        """Per-policy mean outcome over the chains, shape (n, 3) (dyaw: circular mean).

        Non-finite samples are skipped; a policy with none is a zero move.
        """
        y = self.outcomes
        ok = np.isfinite(y).all(axis=2)
        w = ok.astype(float)
        count = np.maximum(w.sum(0), 1.0)
        xy = np.where(ok[..., None], y[..., :2], 0.0).sum(0) / count[:, None]
        yaw = np.where(ok, y[..., 2], 0.0)
        s = (w * np.sin(yaw)).sum(0)
        c = (w * np.cos(yaw)).sum(0)
        dyaw = np.where(ok.any(0), np.arctan2(s, c), 0.0)
        return np.concatenate([xy, dyaw[:, None]], axis=1)

    def noise_var(self) -> np.ndarray:
        """Observation noise variance per dim, shape (3,): the mean over policies of the
        unbiased variance of their reset-free outcomes (dyaw wrapped about the circular mean).

        Needs at least 2 chains; at least :data:`NOISE_FLOOR`.
        """
        if self.n_chains < 2:
            raise ValueError("the reset-free spread needs at least 2 chains")
        y = self.outcomes.copy()
        y[..., 2] = wrap_angle(y[..., 2] - self.mean()[None, :, 2])
        ok = np.isfinite(y).all(axis=2)
        n_ok = ok.sum(0)
        use = n_ok >= 2
        if not use.any():
            return np.array(NOISE_FLOOR)
        var = np.empty((int(use.sum()), 3))
        for d in range(3):
            col = np.where(ok, y[..., d], np.nan)[:, use]
            var[:, d] = np.nanvar(col, axis=0, ddof=1)
        return np.maximum(var.mean(0), NOISE_FLOOR)

    def flip_rate(self) -> float:
        return float(self.flipped.mean()) if self.flipped.size else math.nan


def noise_policies(n_policies: int, k: int, rng: np.random.Generator) -> np.ndarray:
    """``min(k, n_policies)`` distinct policies drawn without replacement, sorted, shape (k,)."""
    return np.sort(rng.choice(n_policies, size=min(k, n_policies), replace=False))


def run_chain(
    world: HexapodWorld, params: np.ndarray, order: np.ndarray, warmup: int
) -> tuple[np.ndarray, np.ndarray]:
    """Run ``params[warmup]`` and then ``params[order]`` back to back from one reset.

    Parameters
    ----------
    world : HexapodWorld
    params : array of shape (K, P)
    order : int array of shape (n,)
        The measured policies, in execution order.
    warmup : int
        A policy run first and not measured, so that the first measured action does not
        start from the reset.

    Returns
    -------
    outcomes : ndarray of shape (n, 3)
        NaN for a non-finite rollout.
    flipped : bool ndarray of shape (n,)
    """
    world.reset()
    out = np.full((len(order), 3), np.nan)
    flipped = np.zeros(len(order), bool)
    for j, a in enumerate([warmup, *order]):
        before = world.pose()
        roll = world.rollout(params[a])
        if roll.flipped or roll.nonfinite:
            end = roll.end_pose if all(map(math.isfinite, roll.end_pose)) else before
            world.reset(end)
        if j == 0:
            continue
        flipped[j - 1] = roll.flipped
        if not roll.nonfinite:
            out[j - 1] = roll.outcome
    return out, flipped


def measure_chain(
    spec_json: str,
    settings: SimSettings,
    params: np.ndarray,
    policy_ids: np.ndarray,
    seed: int,
) -> tuple[np.ndarray, np.ndarray]:
    """One chain over ``policy_ids`` in ``spec_json``'s condition (a worker entry point).

    The execution order and the warm-up policy come from ``seed``; the outcomes are returned
    in ``policy_ids`` order (see :func:`run_chain`).

    Parameters
    ----------
    spec_json : str
        A :class:`~clusterte.sim.conditions.ConditionSpec` as JSON.
    settings : SimSettings
    params : array of shape (K, P)
    policy_ids : int array of shape (n,)
    seed : int

    Returns
    -------
    outcomes : ndarray of shape (n, 3)
    flipped : bool ndarray of shape (n,)
    """
    params = np.asarray(params, dtype=float)
    policy_ids = np.asarray(policy_ids, dtype=np.int64)
    rng = np.random.default_rng(seed)
    perm = rng.permutation(len(policy_ids))
    warmup = int(rng.integers(len(params)))
    with HexapodWorld(ConditionSpec.model_validate_json(spec_json), settings) as world:
        out, flipped = run_chain(world, params, policy_ids[perm], warmup)
    inverse = np.empty_like(perm)
    inverse[perm] = np.arange(len(perm))
    return out[inverse], flipped[inverse]


def measure_reset_free(
    spec_json: str,
    settings: SimSettings,
    params: np.ndarray,
    policy_ids: np.ndarray,
    seeds: list[int],
    workers: int = 1,
    dask_address: str | None = None,
) -> ResetFreeOutcomes:
    """One chain per seed over ``policy_ids`` in one condition, in parallel.

    Chains run in a local process pool (``workers > 1``), on the Dask cluster at
    ``dask_address``, or here; each is deterministic given its seed.

    Parameters
    ----------
    spec_json : str
    settings : SimSettings
    params : array of shape (K, P)
    policy_ids : int array of shape (n,)
    seeds : list of S int
    workers : int, default=1
    dask_address : str, optional

    Returns
    -------
    ResetFreeOutcomes
        ``S`` chains.
    """
    args = (spec_json, settings, np.asarray(params, float), np.asarray(policy_ids, np.int64))
    if dask_address is not None:
        from distributed import Client

        client = Client(dask_address, set_as_default=False)
        try:
            parts = client.gather(
                [client.submit(measure_chain, *args, s, pure=False) for s in seeds]
            )
        finally:
            client.close()
    elif workers <= 1:
        parts = [measure_chain(*args, s) for s in seeds]
    else:
        from clusterte.sim.evaluator import process_pool

        pool = process_pool(workers)
        parts = [f.result() for f in [pool.submit(measure_chain, *args, s) for s in seeds]]
    return ResetFreeOutcomes(
        args[3], np.stack([p[0] for p in parts]), np.stack([p[1] for p in parts])
    )
