"""Kernel hyperparameters learned from the fleet for priors whose means stay fixed.

The attribution baselines of issue #22 (``rte_fleet``, ``sim_mixture_fleet``) keep their prior
means (the intact outcome; the intact and simulated conditions' outcomes) and take from the
fleet only what the cluster priors also learn: length scales, signal variance and noise, by
marginal likelihood over the fleet's experiences.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from clusterte.gp import Kernel, fit_kernel, log_marginal_likelihood
from clusterte.priors._experience import D_OUT, as_experiences

__all__ = ["SharedKernels", "fit_shared_kernels"]


@dataclass(frozen=True)
class SharedKernels:
    """Result of :func:`fit_shared_kernels`.

    Parameters
    ----------
    kernels : tuple of 3 Kernel
        One per output dimension, shared by every prior mean.
    assignment : int array of shape (E,)
        The prior mean each experience's residuals were taken from in the last fit.
    log_marginal : float
        Sum over experiences of their log marginal likelihood under their assigned mean.
    """

    kernels: tuple[Kernel, ...]
    assignment: np.ndarray
    log_marginal: float


def _residuals(exps, features, means, assignment, d):
    X = [features[e.policy_ids] for e in exps]
    r = [
        e.outcomes[:, d] - means[a][e.policy_ids, d] for e, a in zip(exps, assignment, strict=True)
    ]
    return X, r


def fit_shared_kernels(
    experiences: Sequence[Any],
    features: np.ndarray,
    means: np.ndarray,
    start: Sequence[Kernel],
    bounds: np.ndarray,
    *,
    iterations: int = 2,
    n_restarts: int = 1,
    seed: int = 0,
) -> SharedKernels:
    """Kernels shared by C fixed prior means, fitted by marginal likelihood on experiences.

    Hard EM: each experience takes its residuals from the mean that explains it best under the
    current kernels (C = 1: the one mean), then one maximum-likelihood kernel per output
    dimension is fitted over all experiences' residuals (independent blocks); ``iterations``
    rounds from ``start``.

    Parameters
    ----------
    experiences : sequence of E experiences (any form ``as_experiences`` takes), E >= 1
    features : array of shape (K, q)
        GP inputs of the policies.
    means : array of shape (C, K, 3)
        The fixed prior means (finite).
    start : sequence of 3 Kernel
        Initial kernels (their kind is kept).
    bounds : array of shape (q + 2, 2)
        Log-space bounds of ``Kernel.theta`` (see :func:`clusterte.gp.default_bounds`).
    iterations : int, default=2
    n_restarts : int, default=1
        Random restarts of each kernel fit.
    seed : int, default=0

    Returns
    -------
    SharedKernels
    """
    exps = [e for e in as_experiences(experiences) if e.n > 0]
    if not exps:
        raise ValueError("fit_shared_kernels needs at least one experience with observations")
    means = np.asarray(means, dtype=float)
    features = np.asarray(features, dtype=float)
    if means.ndim != 3 or means.shape[1:] != (features.shape[0], D_OUT):
        raise ValueError(
            f"means must have shape (C, {features.shape[0]}, {D_OUT}); got {means.shape}"
        )
    if not np.all(np.isfinite(means)):
        raise ValueError("means must be finite (fill invalid rollouts first)")
    kernels = tuple(start)
    if len(kernels) != D_OUT:
        raise ValueError(f"start must hold {D_OUT} kernels; got {len(kernels)}")
    rng = np.random.default_rng(seed)
    C = means.shape[0]
    assignment = np.zeros(len(exps), dtype=np.int64)
    for _ in range(max(int(iterations), 1)):
        if C > 1:
            ll = np.zeros((len(exps), C))
            for c in range(C):
                for d in range(D_OUT):
                    X, r = _residuals(exps, features, means, np.full(len(exps), c), d)
                    for e in range(len(exps)):
                        ll[e, c] += log_marginal_likelihood(
                            kernels[d].theta, kernels[d].kind, [X[e]], [r[e]], False
                        )
            assignment = np.argmax(ll, axis=1)
        kernels = tuple(
            fit_kernel(
                kernels[d].kind,
                *_residuals(exps, features, means, assignment, d),
                theta0=kernels[d].theta,
                bounds=bounds,
                n_restarts=n_restarts,
                rng=rng,
            )
            for d in range(D_OUT)
        )
    total = sum(
        log_marginal_likelihood(
            kernels[d].theta,
            kernels[d].kind,
            *_residuals(exps, features, means, assignment, d),
            False,
        )
        for d in range(D_OUT)
    )
    return SharedKernels(kernels, assignment, float(total))
