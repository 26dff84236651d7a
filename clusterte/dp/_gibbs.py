"""The Gibbs sampler's driver: initial state, sweeps, best-state selection, the model."""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from clusterte.dp._config import DPConfig
from clusterte.dp._sampler import Sampler
from clusterte.priors import ClusterModel, ClusterPrior, ExperienceBlocks

__all__ = ["fit_partition", "gibbs_cluster"]


def _as_labels(init: Any, ids: list[str]) -> np.ndarray:
    if isinstance(init, Mapping):
        raw = np.array([int(init.get(i, -1)) for i in ids], dtype=np.int64)
    else:
        raw = np.asarray(init, dtype=np.int64).reshape(-1)
        if raw.shape != (len(ids),):
            raise ValueError(f"init assignment must have shape ({len(ids)},); got {raw.shape}")
    out = np.full(len(ids), -1, dtype=np.int64)
    uniq = [u for u in dict.fromkeys(raw.tolist()) if u >= 0]  # first-appearance order
    for new, u in enumerate(uniq):
        out[raw == u] = new
    return out


def _build_model(
    snapshot: dict,
    blocks: ExperienceBlocks,
    sampler: Sampler,
    cfg: DPConfig,
    trace: list[dict],
    best_sweep: int | None,
    repertoire_id: str | None,
    feature_spec: Any,
) -> ClusterModel:
    ids = blocks.ids
    assign = snapshot["assign"]
    E = max(len(ids), 1)
    items = []
    for z, (alpha, kernels, source, n) in snapshot["clusters"].items():
        idx = np.flatnonzero(assign == z)
        items.append((-n, int(idx[0]), alpha, kernels, source, idx))
    items.sort(key=lambda t: (t[0], t[1]))
    clusters = [
        ClusterPrior(
            alpha=alpha,
            kernels=kernels,
            weight=len(idx) / E,
            members=tuple(ids[i] for i in idx),
            source=source,
        )
        for _, _, alpha, kernels, source, idx in items
    ]
    return ClusterModel(
        clusters=clusters,
        rank=blocks.rank,
        kernel_kind=cfg.kernel_kind,
        feature_spec=feature_spec,
        repertoire_id=repertoire_id,
        experience_ids=ids,
        dp_alpha=cfg.concentration,
        trace=trace,
        prior_var=sampler.prior_var.copy(),
        best_sweep=best_sweep,
        config=cfg.to_dict(),
    )


def _start_state(
    sampler: Sampler,
    labels: np.ndarray,
    init_kernels: dict[int, tuple],
    init_source: dict[int, int | None],
) -> None:
    """Put the experiences labelled ``>= 0`` into their clusters (their kernels, if given, and
    source conditions), then fit the clusters' coefficients."""
    n_init = int(labels.max()) + 1 if labels.size and labels.max() >= 0 else 0
    if n_init:
        sets = [sampler.default_kernels]
        for c in range(n_init):
            kernels = init_kernels.get(c, sampler.default_kernels)
            if kernels not in sets:
                sets.append(kernels)
        sampler.set_kernel_sets(sets)
        if sampler.capacity < n_init:
            sampler.grow(max(n_init, 2 * sampler.capacity))
        for c in range(n_init):
            idx = np.flatnonzero(labels == c)
            source = init_source.get(c)
            if source is None or not 0 <= source < sampler.condition_alpha.shape[0]:
                source = int(np.argmax(sampler.condition_ll[idx].sum(axis=0)))
            sampler.kernel_idx[c] = sets.index(init_kernels.get(c, sampler.default_kernels))
            sampler.source[c] = source
            sampler.prior_center[c] = sampler.condition_alpha[source]
            sampler.sizes[c] = idx.size
            sampler.assignment[idx] = c
        sampler.refit_coefficients(sampler.members())


def gibbs_cluster(
    experiences: Sequence[Any],
    features: np.ndarray,
    intact: np.ndarray,
    vectors: np.ndarray,
    sim_outcomes: np.ndarray,
    config: DPConfig | None = None,
    init: ClusterModel | np.ndarray | Mapping[str, int] | None = None,
    progress: Callable[[dict], None] | None = None,
    *,
    repertoire_id: str | None = None,
    feature_spec: Any = None,
) -> tuple[ClusterModel, list[dict]]:
    """Cluster experiences with a DP mixture of GPs (rules in :mod:`clusterte.dp`).

    Parameters
    ----------
    experiences : sequence of length E
        Experiences in any form :func:`clusterte.priors.as_experiences` takes; unique ids.
    features : array of shape (K, q)
        GP input features of the policies.
    intact : array of shape (K, 3)
        Intact outcomes.
    vectors : array of shape (3, r, K)
        Basis vectors.
    sim_outcomes : array of shape (M, K, 3)
        Outcomes in the simulated conditions (M may be 0).
    config : DPConfig, optional
        Default settings if None.
    init : ClusterModel, int array of shape (E,) or mapping str -> int, optional
        Warm start: a previous :class:`~clusterte.priors.ClusterModel` (matched by
        experience id), or an assignment (labels, -1 = unassigned, or a mapping id ->
        label) whose clusters start with the default kernels.
    progress : callable, optional
        Called after every sweep with a copy of that sweep's trace record.
    repertoire_id : str, optional
        Stored in the returned model.
    feature_spec : JSON-able, optional
        Stored in the returned model.

    Returns
    -------
    model : ClusterModel
        The best state (C clusters, largest first).
    trace : list of dict
        One record per sweep: ``sweep``, ``log_prob``, ``log_prior``, ``log_lik``,
        ``n_clusters``, ``changed`` (moves that changed an assignment), ``splits``,
        ``merges``, ``seconds`` (whole sweep), ``seconds_moves`` (Gibbs moves and split /
        merge), ``seconds_kernels`` (kernel MLE).
    """
    cfg = config or DPConfig()
    with _blas_limit(cfg.blas_threads):
        return _gibbs_cluster(
            experiences,
            features,
            intact,
            vectors,
            sim_outcomes,
            cfg,
            init,
            progress,
            repertoire_id,
            feature_spec,
        )


def _blas_limit(threads: int | None) -> contextlib.AbstractContextManager:
    if threads is None:
        return contextlib.nullcontext()
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - threadpoolctl ships with scikit-learn
        return contextlib.nullcontext()
    return threadpool_limits(limits=int(threads), user_api="blas")


def _gibbs_cluster(
    experiences: Sequence[Any],
    features: np.ndarray,
    intact: np.ndarray,
    vectors: np.ndarray,
    sim_outcomes: np.ndarray,
    cfg: DPConfig,
    init: ClusterModel | np.ndarray | Mapping[str, int] | None,
    progress: Callable[[dict], None] | None,
    repertoire_id: str | None,
    feature_spec: Any,
) -> tuple[ClusterModel, list[dict]]:
    rng = np.random.default_rng(cfg.seed)
    blocks = ExperienceBlocks(experiences, features, intact, vectors)
    sampler = Sampler(blocks, sim_outcomes, cfg, rng)
    ids = blocks.ids

    # ---- initial state
    labels = np.full(blocks.E, -1, dtype=np.int64)
    init_kernels: dict[int, tuple] = {}
    init_source: dict[int, int | None] = {}
    if isinstance(init, ClusterModel):
        labels = init.assignment(ids)
        for c, cl in enumerate(init.clusters):
            init_kernels[c] = tuple(cl.kernels)
            init_source[c] = cl.source
        used = sorted(set(labels[labels >= 0].tolist()))
        remap = {c: i for i, c in enumerate(used)}
        init_kernels = {remap[c]: init_kernels[c] for c in used}
        init_source = {remap[c]: init_source[c] for c in used}
        labels = np.array([remap.get(int(v), -1) for v in labels], dtype=np.int64)
    elif init is not None:
        labels = _as_labels(init, ids)
    _start_state(sampler, labels, init_kernels, init_source)
    for e in rng.permutation(np.flatnonzero(labels < 0)):
        sampler.gibbs_step(int(e))

    # ---- sweeps
    trace: list[dict] = []
    best: tuple[float, dict, int] | None = None  # set by sweep 0 or the last sweep
    if cfg.sweeps == 0:
        t0 = time.perf_counter()
        t_kernels = sampler.refit(cfg.fit_kernels)
        log_joint, log_prior, log_lik = sampler.log_joint()
        trace.append(
            {
                "sweep": 0,
                "log_prob": log_joint,
                "log_prior": log_prior,
                "log_lik": log_lik,
                "n_clusters": int(sampler.active_slots().size),
                "changed": 0,
                "splits": 0,
                "merges": 0,
                "seconds": time.perf_counter() - t0,
                "seconds_moves": 0.0,
                "seconds_kernels": t_kernels,
            }
        )
        best = (log_joint, sampler.snapshot(), 0)
    for sweep in range(cfg.sweeps):
        t0 = time.perf_counter()
        changed = 0
        for e in rng.permutation(blocks.E):
            changed += sampler.gibbs_step(int(e))
        splits, merges = sampler.split_merge() if cfg.split_merge else (0, 0)
        t_moves = time.perf_counter() - t0
        t_kernels = sampler.refit(cfg.fit_kernels)
        log_joint, log_prior, log_lik = sampler.log_joint()
        rec = {
            "sweep": sweep,
            "log_prob": log_joint,
            "log_prior": log_prior,
            "log_lik": log_lik,
            "n_clusters": int(sampler.active_slots().size),
            "changed": int(changed),
            "splits": int(splits),
            "merges": int(merges),
            "seconds": time.perf_counter() - t0,
            "seconds_moves": t_moves,
            "seconds_kernels": t_kernels,
        }
        trace.append(rec)
        eligible = sweep >= cfg.burn_in or cfg.burn_in >= cfg.sweeps and sweep == cfg.sweeps - 1
        if eligible and (best is None or log_joint > best[0]):
            best = (log_joint, sampler.snapshot(), sweep)
        if progress is not None:
            progress(dict(rec))
    assert best is not None
    model = _build_model(best[1], blocks, sampler, cfg, trace, best[2], repertoire_id, feature_spec)
    return model, trace


def fit_partition(
    experiences: Sequence[Any],
    labels: np.ndarray | Mapping[str, int],
    features: np.ndarray,
    intact: np.ndarray,
    vectors: np.ndarray,
    sim_outcomes: np.ndarray,
    config: DPConfig | None = None,
    *,
    repertoire_id: str | None = None,
    feature_spec: Any = None,
) -> ClusterModel:
    """Cluster priors for a fixed partition: the DP's cluster model without the DP.

    Every experience stays in the cluster ``labels`` gives it; as after each Gibbs sweep, each
    cluster's source condition, coefficients and (``config.fit_kernels``) kernels by marginal
    likelihood are refitted, ``config.sweeps`` times. With one label for all this is one prior
    fitted to the whole fleet (``fleet_pooled``); with the hidden situations' labels, the
    clustering's ceiling (``proposed_truth``).

    Parameters
    ----------
    experiences : sequence of length E
        Any form :func:`clusterte.priors.as_experiences` takes; unique ids.
    labels : int array of shape (E,) or mapping str -> int
        Cluster of every experience (any non-negative integers; a mapping by id).
    features : array of shape (K, q)
    intact : array of shape (K, 3)
    vectors : array of shape (3, r, K)
    sim_outcomes : array of shape (M, K, 3)
    config : DPConfig, optional

    Returns
    -------
    ClusterModel
        One cluster per distinct label, largest first; ``trace`` has one record per refit.

    Raises
    ------
    ValueError
        If an experience has no label (or a negative one).
    """
    cfg = config or DPConfig()
    with _blas_limit(cfg.blas_threads):
        rng = np.random.default_rng(cfg.seed)
        blocks = ExperienceBlocks(experiences, features, intact, vectors)
        given = _as_labels(labels, blocks.ids)
        if (given < 0).any():
            missing = [blocks.ids[i] for i in np.flatnonzero(given < 0)[:3]]
            raise ValueError(f"every experience needs a label >= 0; none for {missing}")
        sampler = Sampler(blocks, sim_outcomes, cfg, rng)
        _start_state(sampler, given, {}, {})
        trace: list[dict] = []
        for sweep in range(max(cfg.sweeps, 1)):
            t0 = time.perf_counter()
            t_kernels = sampler.refit(cfg.fit_kernels)
            log_joint, log_prior, log_lik = sampler.log_joint()
            trace.append(
                {
                    "sweep": sweep,
                    "log_prob": log_joint,
                    "log_prior": log_prior,
                    "log_lik": log_lik,
                    "n_clusters": int(sampler.active_slots().size),
                    "seconds": time.perf_counter() - t0,
                    "seconds_kernels": t_kernels,
                }
            )
        return _build_model(
            sampler.snapshot(),
            blocks,
            sampler,
            cfg,
            trace,
            len(trace) - 1,
            repertoire_id,
            feature_spec,
        )
