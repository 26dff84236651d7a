"""Synthetic experiences from the seed's linear model (eq. 15), for tests and benchmarks."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from clusterte.priors import D_OUT, Experience

__all__ = ["SyntheticProblem", "synthetic_problem"]


@dataclass
class SyntheticProblem:
    """Data from the seed's linear model (eq. 15), for tests and benchmarks.

    Parameters
    ----------
    features : array of shape (K, 2)
        Policy descriptors in [-1, 1]^2.
    intact : array of shape (K, 3)
        Intact outcomes.
    vectors : array of shape (3, r, K)
        SVD basis of the simulated shifts.
    singular_values : array of shape (3, min(M, K))
    sim_outcomes : array of shape (M, K, 3)
    experiences : list of E Experience
    labels : int array of shape (E,)
        Hidden cluster of each experience.
    cluster_outcomes : array of shape (C, K, 3)
        Noise-free outcomes of the hidden situations.
    sub_labels : int array of shape (E,)
        Hidden environment of each experience within its situation (all 0 with one
        environment per situation).
    sub_outcomes : array of shape (C, S, K, 3)
        Noise-free outcomes of each situation's S environments.
    """

    features: np.ndarray
    intact: np.ndarray
    vectors: np.ndarray
    singular_values: np.ndarray
    sim_outcomes: np.ndarray
    experiences: list[Experience] = field(default_factory=list)
    labels: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    cluster_outcomes: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 3)))
    sub_labels: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    sub_outcomes: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 0, 3)))


def _smooth(rng: np.random.Generator, X: np.ndarray, n_fun: int) -> np.ndarray:
    """(K, n_fun) random smooth functions of the descriptors ``X`` (K, 2)."""
    W = rng.normal(0.0, 1.5, size=(n_fun, 3, 2))
    ph = rng.uniform(0, 2 * np.pi, size=(n_fun, 3))
    amp = rng.normal(0.0, 1.0, size=(n_fun, 3)) / np.sqrt(3)
    return np.einsum("fj,kfj->kf", amp, np.sin(np.einsum("fjq,kq->kfj", W, X) + ph))


def _draw_env(rng: np.random.Generator, h: int, env_scale: float) -> tuple[np.ndarray, np.ndarray]:
    """One condition's ``(eps (3, h), eps0 (3,))``."""
    return (
        rng.normal(0.0, env_scale, size=(D_OUT, h)),
        rng.normal(0.0, env_scale / 3.0, size=D_OUT),
    )


def _outcome(intact: np.ndarray, beta: np.ndarray, eps: np.ndarray, eps0: np.ndarray) -> np.ndarray:
    """(K, 3) outcomes of eq. 15 under the condition ``(eps, eps0)``."""
    return intact + np.einsum("kdh,dh->kd", beta, eps) + eps0


def _svd_basis(
    sim: np.ndarray, intact: np.ndarray, r: int, K: int
) -> tuple[np.ndarray, np.ndarray]:
    """``(vectors (3, r, K), singular values (3, min(M, K)))`` of the simulated shifts."""
    n_sim = len(sim)
    vectors = np.zeros((D_OUT, r, K))
    svals = np.zeros((D_OUT, min(n_sim, K)))
    for d in range(D_OUT):
        if n_sim:
            _, s, Vt = np.linalg.svd(sim[:, :, d] - intact[:, d], full_matrices=False)
            vectors[d] = Vt[:r]
            svals[d] = s
    return vectors, svals


def _sub_outcomes(
    rng: np.random.Generator, X: np.ndarray, truth: np.ndarray, sub_per_cluster: int, scale: float
) -> np.ndarray:
    """(C, S, K, 3) outcomes of each situation's S environments."""
    if sub_per_cluster > 1:
        # smooth deviations outside the linear model: a cluster's one prior mean cannot tell
        # its environments apart, a GP posterior of each can
        return np.stack(
            [[t + scale * _smooth(rng, X, D_OUT) for _ in range(sub_per_cluster)] for t in truth]
        )
    return truth[:, None]


def _draw_experiences(
    rng: np.random.Generator,
    sub: np.ndarray,
    sizes: Sequence[int],
    n_obs: tuple[int, int],
    noise: float,
) -> tuple[list[Experience], list[int], list[int]]:
    """``(experiences, situation labels, environment labels)``, situation by situation."""
    K = sub.shape[2]
    exps, labels, sub_labels = [], [], []
    for c, size in enumerate(sizes):
        for j in range(int(size)):
            n = int(rng.integers(n_obs[0], n_obs[1] + 1))
            p = rng.integers(0, K, size=n)
            s_env = j % sub.shape[1]
            y = sub[c, s_env, p] + rng.normal(0.0, noise, size=(n, D_OUT))
            exps.append(Experience(f"exp{len(exps):05d}", p, y))
            labels.append(c)
            sub_labels.append(s_env)
    return exps, labels, sub_labels


def synthetic_problem(
    n_policies: int = 300,
    n_sim: int = 12,
    n_clusters: int = 4,
    per_cluster: int | Sequence[int] = 15,
    n_obs: tuple[int, int] = (15, 20),
    env_dim: int = 4,
    rank: int | None = None,
    env_scale: float = 0.1,
    noise: float = 0.02,
    seed: int = 0,
    sub_per_cluster: int = 1,
    sub_scale: float = 0.05,
) -> SyntheticProblem:
    """Generate outcomes ``x_d = beta_d(pi)^T eps + beta0_d(pi) + eps0_d + c_d`` (seed eq. 15).

    ``beta`` (per policy, ``env_dim`` per dimension) and ``beta0`` are smooth random functions
    of the 2-D policy descriptor; the intact robot has ``eps = 0, eps0 = 0``. ``n_sim``
    simulated conditions and ``n_clusters`` hidden situations draw independent ``eps ~
    N(0, env_scale^2 I)`` and ``eps0 ~ N(0, (env_scale / 3)^2)``. The basis is the SVD of the
    simulated shifts per dimension (rank ``rank``, default ``min(n_sim, env_dim + 1)``).
    Each experience executes policies drawn uniformly from the repertoire and observes the
    hidden situation's outcome plus N(0, noise^2) noise; lengths are uniform in ``n_obs``
    (inclusive). With ``sub_per_cluster = S > 1`` each situation holds S environments (a
    two-level structure, seed §5): environment ``s`` adds ``sub_scale`` times a random smooth
    function of the descriptor (outside the linear model of eq. 15) to its situation's
    outcome, and the situation's experiences are dealt to its environments in turn.

    Parameters
    ----------
    n_policies : int, default=300
        K.
    n_sim : int, default=12
        M simulated conditions.
    n_clusters : int, default=4
        C hidden situations.
    per_cluster : int or sequence of C int, default=15
        Experiences per hidden situation.
    n_obs : tuple of 2 int, default=(15, 20)
        Range of observations per experience.
    env_dim : int, default=4
    rank : int, optional
    env_scale : float, default=0.1
    noise : float, default=0.02
    seed : int, default=0
    sub_per_cluster : int, default=1
        Environments per situation.
    sub_scale : float, default=0.05
        Amplitude of an environment's deviation from its situation.

    Returns
    -------
    SyntheticProblem
    """
    rng = np.random.default_rng(seed)
    K, h = n_policies, env_dim
    X = rng.uniform(-1.0, 1.0, size=(K, 2))
    beta = _smooth(rng, X, D_OUT * h).reshape(K, D_OUT, h)
    intact = 0.3 * _smooth(rng, X, D_OUT) + np.array([0.05, 0.0, 0.0])
    sim = (
        np.stack([_outcome(intact, beta, *_draw_env(rng, h, env_scale)) for _ in range(n_sim)])
        if n_sim
        else np.zeros((0, K, 3))
    )
    r = min(n_sim, h + 1) if rank is None else int(rank)
    vectors, svals = _svd_basis(sim, intact, r, K)
    envs = [_draw_env(rng, h, env_scale) for _ in range(n_clusters)]
    truth = np.stack([_outcome(intact, beta, *env) for env in envs])
    sub = _sub_outcomes(rng, X, truth, sub_per_cluster, sub_scale)
    sizes = [per_cluster] * n_clusters if np.isscalar(per_cluster) else list(per_cluster)
    exps, labels, sub_labels = _draw_experiences(rng, sub, sizes, n_obs, noise)
    return SyntheticProblem(
        features=X,
        intact=intact,
        vectors=vectors,
        singular_values=svals,
        sim_outcomes=sim,
        experiences=exps,
        labels=np.array(labels, dtype=np.int64),
        cluster_outcomes=truth,
        sub_labels=np.array(sub_labels, dtype=np.int64),
        sub_outcomes=sub,
    )
