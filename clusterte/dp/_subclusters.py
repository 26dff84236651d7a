"""A second Dirichlet process within each cluster: sub-clusters of one environment (seed §5).

The first DP (:func:`clusterte.dp.gibbs_cluster`) lets the experiences of a cluster share a
prior mean and a kernel only: each experience is its own GP block (seed Fig. 1). Within a
cluster, a second DP groups the experiences whose observations one latent function explains:
a sub-cluster ``s`` has ``f_s ~ GP(mu_c, k_c)`` (the cluster's mean and kernel, per output
dimension) and its experiences observe ``f_s`` plus the cluster's noise. Gibbs sampling with
the CRP prior scores experience ``e`` by its posterior predictive::

    p(s_e = s | ...) ∝ N_-e,s  N(y_e; m_s(p_e), S_s(p_e, p_e) + sigma^2 I)
    p(s_e = new | ...) ∝ alpha N(y_e; mu_c(p_e), k_c(p_e, p_e) + sigma^2 I)

where ``m_s``, ``S_s`` is the GP posterior given the sub-cluster's pooled observations
(:class:`PooledPosterior`, exact: pooling per policy loses nothing). A sub-cluster's
posterior conditions on at most ``max_pooled`` of its members (the first in a fixed seeded
order): more robots of one environment add little to a posterior already near its noise
floor, and the cap keeps a sweep linear in the number of experiences. The sampler runs
``sweeps`` sweeps from a sequential CRP placement and keeps the last state. Kernels, prior
means and the first-level assignment stay fixed.
"""

from __future__ import annotations

import math
import time
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.linalg import cho_solve, cholesky, solve_triangular

from clusterte.gp import Kernel, kernel_matrix
from clusterte.priors import D_OUT, ClusterModel, Experience, PooledData, Subcluster, as_experiences
from clusterte.seeding import subcluster_rng

__all__ = ["PooledPosterior", "SubclusterConfig", "batch_posterior", "fit_subclusters"]

_LOG_2PI = math.log(2.0 * math.pi)
_JITTERS = (0.0, 1e-10, 1e-8, 1e-6, 1e-4)


@dataclass(frozen=True)
class SubclusterConfig:
    """Settings of the second DP.

    Parameters
    ----------
    alpha : float, default=1.0
        CRP concentration within a cluster.
    sweeps : int, default=5
        Gibbs sweeps per cluster (after a sequential CRP placement).
    max_pooled : int, default=8
        Members a sub-cluster's posterior conditions on.
    seed : int, default=0
    """

    alpha: float = 1.0
    sweeps: int = 5
    max_pooled: int = 8
    seed: int = 0

    def __post_init__(self) -> None:
        if not self.alpha > 0:
            raise ValueError(f"alpha must be > 0; got {self.alpha}")
        if self.sweeps < 0 or self.max_pooled < 1:
            raise ValueError("sweeps must be >= 0 and max_pooled >= 1")


def _cholesky(A: np.ndarray) -> np.ndarray:
    scale = float(np.mean(np.diag(A))) if len(A) else 1.0
    for rel in _JITTERS:
        try:
            return cholesky(A + rel * scale * np.eye(len(A)), lower=True)
        except np.linalg.LinAlgError:
            continue
    raise np.linalg.LinAlgError("covariance is not positive definite even with jitter")


def _log_normal(y: np.ndarray, mean: np.ndarray, cov: np.ndarray) -> float:
    L = _cholesky(cov)
    a = solve_triangular(L, y - mean, lower=True)
    return float(-0.5 * a @ a - np.log(np.diag(L)).sum() - 0.5 * len(y) * _LOG_2PI)


class PooledPosterior:
    """GP posterior of one sub-cluster's latent outcome over all K policies.

    Parameters
    ----------
    kernels : sequence of 3 Kernel
        The cluster's kernels (their ``noise_var`` is the per-observation noise).
    features : array of shape (K, q)
    prior_mean : array of shape (K, 3)
        The cluster's prior mean.
    pooled : PooledData
        The sub-cluster's observations (may be empty: the posterior is the prior).

    Attributes
    ----------
    mean : ndarray of shape (K, 3)
        Posterior mean.
    var : ndarray of shape (K, 3)
        Posterior latent variance (noise not included), clipped at 0.
    """

    def __init__(
        self,
        kernels: Sequence[Kernel],
        features: np.ndarray,
        prior_mean: np.ndarray,
        pooled: PooledData,
    ) -> None:
        self.kernels = tuple(kernels)
        self.features = np.asarray(features, dtype=float)
        self.prior_mean = np.asarray(prior_mean, dtype=float)
        K = self.features.shape[0]
        if self.prior_mean.shape != (K, D_OUT):
            raise ValueError(f"prior_mean must have shape ({K}, {D_OUT}); got {prior_mean.shape}")
        if pooled.n and (pooled.policy_ids.min() < 0 or pooled.policy_ids.max() >= K):
            raise ValueError(f"pooled policy ids must lie in [0, {K})")
        self.pooled = pooled
        X = self.features[pooled.policy_ids]
        noise = pooled.noise_var([k.noise_var for k in self.kernels])
        self._V = np.zeros((D_OUT, pooled.n, K))  # L^-1 k(X, all)
        self.mean = self.prior_mean.copy()
        self.var = np.empty((K, D_OUT))
        for d, k in enumerate(self.kernels):
            self.var[:, d] = k.signal_var
            if not pooled.n:
                continue
            L = _cholesky(kernel_matrix(k, X, X) + np.diag(noise[:, d]))
            V = solve_triangular(L, kernel_matrix(k, X, self.features), lower=True)
            a = solve_triangular(
                L, pooled.mean[:, d] - self.prior_mean[pooled.policy_ids, d], lower=True
            )
            self._V[d] = V
            self.mean[:, d] += V.T @ a
            self.var[:, d] -= np.einsum("nk,nk->k", V, V)
        self.var = np.maximum(self.var, 0.0)

    def solved_cross(self, policy_ids: np.ndarray) -> np.ndarray:
        """``L^-1 k(pooled, policy_ids)`` per dimension, shape (3, n, m): the posterior
        covariance between policies ``a`` and ``b`` is ``k(a, b) - W[:, :, a]^T W[:, :, b]``."""
        return self._V[:, :, np.asarray(policy_ids, dtype=np.int64)]

    def covariance(self, policy_ids: np.ndarray) -> np.ndarray:
        """Posterior latent covariance between ``policy_ids`` (m,), shape (3, m, m)."""
        idx = np.asarray(policy_ids, dtype=np.int64)
        X = self.features[idx]
        out = np.empty((D_OUT, len(idx), len(idx)))
        for d, k in enumerate(self.kernels):
            W = self._V[d][:, idx]
            out[d] = kernel_matrix(k, X, X) - W.T @ W
        return out

    def log_predictive(self, policy_ids: np.ndarray, outcomes: np.ndarray) -> float:
        """``log p(y | pooled)`` of new observations ``outcomes`` (m, 3) of ``policy_ids``
        (m,), noise included, summed over the 3 dimensions."""
        idx = np.asarray(policy_ids, dtype=np.int64)
        y = np.asarray(outcomes, dtype=float)
        cov = self.covariance(idx)
        return sum(
            _log_normal(
                y[:, d], self.mean[idx, d], cov[d] + self.kernels[d].noise_var * np.eye(len(idx))
            )
            for d in range(D_OUT)
        )


def batch_posterior(
    kernel: Kernel, features: np.ndarray, prior_mean: np.ndarray, policy_ids, values
) -> tuple[np.ndarray, np.ndarray]:
    """Textbook GP posterior over all K candidates from raw observations (for checks).

    Returns mean (K,) and latent covariance (K, K).
    """
    X = features[np.asarray(policy_ids, dtype=np.int64)]
    Kxx = kernel_matrix(kernel, X, X) + kernel.noise_var * np.eye(len(X))
    Kax = kernel_matrix(kernel, features, X)
    c = cho_solve((cholesky(Kxx, lower=True), True), np.eye(len(X)))
    mean = prior_mean + Kax @ c @ (np.asarray(values, float) - prior_mean[policy_ids])
    cov = kernel_matrix(kernel, features, features) - Kax @ c @ Kax.T
    return mean, cov


def _batched_log_normal(y: np.ndarray, mean: np.ndarray, cov: np.ndarray) -> float:
    """Sum over the leading axis of ``log N(y[d]; mean[d], cov[d])``; shapes (3, m), (3, m, m)."""
    try:
        L = np.linalg.cholesky(cov)
    except np.linalg.LinAlgError:
        return sum(_log_normal(y[d], mean[d], cov[d]) for d in range(len(y)))
    a = np.linalg.solve(L, (y - mean)[..., None])[..., 0]
    logdet_half = np.log(np.diagonal(L, axis1=1, axis2=2)).sum()
    return float(-0.5 * (a * a).sum() - logdet_half - 0.5 * y.size * _LOG_2PI)


class _ClusterSampler:
    """Gibbs state of the sub-clusters of one cluster.

    Each sub-cluster keeps its :class:`PooledPosterior` over all K policies, so scoring an
    experience against it is a small (n_e x n_e) solve. Only when a pooled member is scored
    against its own sub-cluster is the posterior without it needed: it is computed at that
    experience's policies alone, and the full posterior is rebuilt only if the member leaves.
    """

    def __init__(
        self,
        experiences: list[Experience],
        kernels: tuple[Kernel, ...],
        features: np.ndarray,
        prior_mean: np.ndarray,
        config: SubclusterConfig,
        rng: np.random.Generator,
        seed_keys: Mapping[str, int] | None = None,
    ) -> None:
        self.exps, self.kernels, self.features = experiences, kernels, features
        self.prior_mean, self.cfg, self.rng = prior_mean, config, rng
        self.noise = np.array([k.noise_var for k in kernels])
        E = len(experiences)
        # the fixed order in which members become a sub-cluster's pooled members
        keys = [e.id if seed_keys is None else seed_keys[e.id] for e in experiences]
        self.rank = np.argsort(
            np.argsort([zlib.crc32(f"{config.seed}:{k}".encode()) for k in keys])
        )
        # prior predictive covariance (noise included), mean and targets of each experience
        self.cov, self.mean0, self.y = [], [], []
        for e in experiences:
            X = features[e.policy_ids]
            eye = np.eye(e.n)
            self.cov.append(np.stack([kernel_matrix(k, X, X) + k.noise_var * eye for k in kernels]))
            self.mean0.append(prior_mean[e.policy_ids].T)
            self.y.append(e.outcomes.T)
        self.prior_ll = np.array(
            [_batched_log_normal(self.y[i], self.mean0[i], self.cov[i]) for i in range(E)]
        )
        self.labels = np.full(E, -1, dtype=np.int64)
        self.members: dict[int, set[int]] = {}
        self.posterior: dict[int, PooledPosterior] = {}
        self._next = 0

    def pooled_members(self, s: int) -> list[int]:
        return sorted(self.members[s], key=lambda i: self.rank[i])[: self.cfg.max_pooled]

    def _pooled(self, s: int) -> PooledData:
        return PooledData.from_experiences([self.exps[i] for i in self.pooled_members(s)])

    def _rebuild(self, s: int) -> None:
        self.posterior[s] = PooledPosterior(
            self.kernels, self.features, self.prior_mean, self._pooled(s)
        )

    def _score(self, i: int, post: PooledPosterior) -> float:
        idx = self.exps[i].policy_ids
        W = post.solved_cross(idx)  # (3, n, m)
        cov = self.cov[i] - np.einsum("dnm,dnk->dmk", W, W)
        return _batched_log_normal(self.y[i], post.mean[idx].T, cov)

    def _score_without(self, i: int, pooled: PooledData) -> float:
        """Score experience ``i`` against pooled data it is not part of, at its policies only."""
        if not pooled.n:
            return float(self.prior_ll[i])
        idx = self.exps[i].policy_ids
        X, Xe = self.features[pooled.policy_ids], self.features[idx]
        noise = pooled.noise_var(self.noise)
        mean = self.mean0[i].copy()
        cov = self.cov[i].copy()
        for d, k in enumerate(self.kernels):
            L = _cholesky(kernel_matrix(k, X, X) + np.diag(noise[:, d]))
            W = solve_triangular(L, kernel_matrix(k, X, Xe), lower=True)
            a = solve_triangular(
                L, pooled.mean[:, d] - self.prior_mean[pooled.policy_ids, d], lower=True
            )
            mean[d] += W.T @ a
            cov[d] -= W.T @ W
        return _batched_log_normal(self.y[i], mean, cov)

    def step(self, i: int) -> None:
        old = int(self.labels[i])
        was_pooled = False
        if old >= 0:
            was_pooled = i in self.pooled_members(old)
            self.members[old].discard(i)
            self.labels[i] = -1
            if not self.members[old]:
                del self.members[old], self.posterior[old]
        labels = sorted(self.members)
        logp = np.empty(len(labels) + 1)
        for j, s in enumerate(labels):
            ll = (
                self._score_without(i, self._pooled(s))
                if s == old and was_pooled
                else self._score(i, self.posterior[s])
            )
            logp[j] = math.log(len(self.members[s])) + ll
        logp[-1] = math.log(self.cfg.alpha) + self.prior_ll[i]
        p = np.exp(logp - logp.max())
        choice = int(self.rng.choice(len(p), p=p / p.sum()))
        new = labels[choice] if choice < len(labels) else None
        if new is not None and new == old:  # back where it was: its posterior is unchanged
            self.members[old].add(i)
            self.labels[i] = old
            return
        if was_pooled and old in self.members:
            self._rebuild(old)
        if new is None:
            new, self._next = self._next, self._next + 1
            self.members[new] = set()
        self.members[new].add(i)
        self.labels[i] = new
        if i in self.pooled_members(new):
            self._rebuild(new)

    def run(self, trace: list[dict] | None = None) -> np.ndarray:
        for sweep in range(self.cfg.sweeps + 1):  # sweep 0: the sequential placement
            t0 = time.perf_counter()
            for i in self.rng.permutation(len(self.exps)):
                self.step(int(i))
            if trace is not None:
                trace.append(
                    {
                        "sweep": sweep,
                        "seconds": time.perf_counter() - t0,
                        "n_subclusters": len(self.members),
                    }
                )
        return self.labels.copy()


def fit_subclusters(
    model: ClusterModel,
    experiences: Sequence,
    features: np.ndarray,
    intact: np.ndarray,
    vectors: np.ndarray,
    config: SubclusterConfig,
    *,
    trace: list[dict] | None = None,
    seed_keys: Mapping[str, int] | None = None,
) -> list[Subcluster]:
    """Sub-clusters of every cluster of ``model`` by the second DP.

    Parameters
    ----------
    model : ClusterModel
        Its clusters, prior means and kernels stay as they are.
    experiences : the experiences ``model`` was fitted on (any form
        :func:`clusterte.priors.as_experiences` takes); ids not in a cluster are ignored.
    features : array of shape (K, q)
        GP inputs of the policies.
    intact : array of shape (K, 3)
    vectors : array of shape (3, r, K)
        The basis ``model``'s coefficients refer to.
    config : SubclusterConfig
    seed_keys : mapping of str to int, optional
        Each experience's seed key (``clusterte.seeding.experience_key``): the order in which
        members become pooled members is drawn from it instead of from the experience id, so
        renaming experiences changes nothing. Must cover every clustered experience.
    trace : list, optional
        Receives one record per cluster and sweep (``cluster``, ``sweep``, ``seconds``,
        ``n_subclusters``; sweep 0 is the sequential placement).

    Returns
    -------
    list of Subcluster
        Grouped by cluster (in cluster order), largest first within a cluster.
    """
    by_id = {e.id: e for e in as_experiences(experiences)}
    means = model.prior_means(intact, vectors)
    rng = subcluster_rng(config.seed)
    out: list[Subcluster] = []
    for c, cluster in enumerate(model.clusters):
        exps = [by_id[m] for m in cluster.members if m in by_id]
        if not exps:
            continue
        sampler = _ClusterSampler(
            exps,
            tuple(cluster.kernels),
            np.asarray(features, float),
            means[c],
            config,
            rng,
            seed_keys,
        )
        records: list[dict] = []
        labels = sampler.run(records)
        if trace is not None:
            trace += [{"cluster": c, **r} for r in records]
        n_c = len(exps)
        groups = sorted(sampler.members, key=lambda s: (-len(sampler.members[s]), s))
        for s in groups:
            pooled_idx = sampler.pooled_members(s)
            out.append(
                Subcluster(
                    cluster=c,
                    members=tuple(exps[i].id for i in sorted(sampler.members[s])),
                    pooled_members=tuple(exps[i].id for i in pooled_idx),
                    pooled=sampler.posterior[s].pooled,
                    weight=float((labels == s).sum() / (n_c + config.alpha)),
                )
            )
    return out
