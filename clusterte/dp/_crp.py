"""The Chinese-restaurant-process prior over partitions (seed eqs. 13-14)."""

from __future__ import annotations

import numpy as np
from scipy.special import gammaln

__all__ = ["concentration_from", "log_crp_prior"]


def concentration_from(p0: float, n0: float) -> float:
    """DP concentration ``alpha`` with ``alpha / (n0 - 1 + alpha) = p0`` (seed eq. 14).

    ``p0`` is the probability of opening a new cluster once ``n0`` experiences are seated;
    the seed's ``p0 = 0.005, n0 = 1000`` give ``alpha = 0.005 * 999 / 0.995 ≈ 5.02``.

    Parameters
    ----------
    p0 : float
        In (0, 1).
    n0 : float
        At least 1.

    Returns
    -------
    float
    """
    p0, n0 = float(p0), float(n0)
    if not 0.0 < p0 < 1.0:
        raise ValueError(f"p0 must be in (0, 1); got {p0}")
    if n0 < 1:
        raise ValueError(f"n0 must be >= 1; got {n0}")
    return p0 * (n0 - 1.0) / (1.0 - p0)


def log_crp_prior(counts: np.ndarray, alpha: float) -> float:
    """Log probability of a partition under CRP(alpha).

    ``C log alpha + sum_c log Gamma(N_c) + log Gamma(alpha) - log Gamma(alpha + N)``.

    Parameters
    ----------
    counts : array of shape (C,)
        Cluster sizes ``N_c`` (zeros are ignored).
    alpha : float
        Concentration.

    Returns
    -------
    float
    """
    counts = np.asarray(counts, dtype=float)
    counts = counts[counts > 0]
    n = counts.sum()
    return float(
        counts.size * np.log(alpha) + gammaln(counts).sum() + gammaln(alpha) - gammaln(alpha + n)
    )
