"""Coefficient fit: the basis coefficients of a cluster's prior mean and their Gaussian prior.

A cluster's prior mean for output dimension ``d`` is ``intact[:, d] + alpha[d, :r] @
vectors[d] + alpha[d, r]``; the coefficients ``alpha_d`` (R = r + 1 of them) have the prior
``N(m_d, diag(Lambda_d))`` and, given experiences, the posterior mean (GLS / MAP estimate)::

    alpha_d = (sum_e A_ed + Lambda_d^-1)^-1 (sum_e b_ed + Lambda_d^-1 m_d)

with the per-experience statistics ``A``, ``b`` of :class:`~clusterte.priors.BlockStats`.
Shapes: ``K`` policies, ``r`` basis rank, ``R = r + 1``, ``M`` simulated conditions, ``E``
experiences.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from clusterte.basis import check_basis
from clusterte.priors._blocks import BlockStats, loglik_from_stats
from clusterte.priors._experience import D_OUT

__all__ = [
    "CoefficientFit",
    "coefficient_prior_variance",
    "collapsed_loglik",
    "condition_coefficients",
    "condition_logliks",
    "solve_coefficients",
]


def condition_coefficients(
    intact: np.ndarray, vectors: np.ndarray, sim_outcomes: np.ndarray
) -> np.ndarray:
    """Basis coefficients of the intact and the simulated conditions.

    Row 0 is the intact condition (all zeros). Row ``m >= 1`` projects the shift
    ``sim_outcomes[m - 1] - intact`` on the basis (least squares on ``vectors[d]^T``; for
    orthonormal SVD vectors these are ``u_mj s_j``), and the offset is the mean of what the
    basis leaves. Exact when the shift lies in the basis span (e.g. a full-rank SVD of these
    shifts).

    Parameters
    ----------
    intact : array of shape (K, 3)
    vectors : array of shape (3, r, K)
    sim_outcomes : array of shape (M, K, 3)
        Outcomes in the simulated conditions (M may be 0).

    Returns
    -------
    ndarray of shape (M + 1, 3, r + 1)
    """
    intact, vectors = check_basis(intact, vectors)
    sim = np.asarray(sim_outcomes, dtype=float)
    if sim.ndim != 3 or sim.shape[1:] != intact.shape:
        raise ValueError(f"sim_outcomes must have shape (M, {intact.shape}); got {sim.shape}")
    M = sim.shape[0]
    r = vectors.shape[1]
    out = np.zeros((M + 1, D_OUT, r + 1))
    if M == 0:
        return out
    for d in range(D_OUT):
        shifts = (sim[:, :, d] - intact[:, d]).T  # (K, M)
        if r:
            coef, *_ = np.linalg.lstsq(vectors[d].T, shifts, rcond=None)  # (r, M)
            out[1:, d, :r] = coef.T
            shifts = shifts - vectors[d].T @ coef
        out[1:, d, r] = shifts.mean(axis=0)
    return out


def coefficient_prior_variance(
    intact: np.ndarray,
    vectors: np.ndarray,
    sim_outcomes: np.ndarray,
    scale: float = 2.0,
    var: float | np.ndarray | None = None,
    floor: float = 1e-12,
) -> np.ndarray:
    """Diagonal prior variance ``Lambda`` of the coefficients.

    If ``var`` is given it is used as is. Otherwise basis weight ``j`` of dimension ``d``
    gets ``scale**2 * mean_m(a_mdj**2)``, the second moment of the simulated conditions'
    coefficients (:func:`condition_coefficients`; ``= scale**2 * s_dj**2 / M`` for an SVD
    basis of those shifts), and the offset gets ``scale**2 * mean_{m,k}(shift_mkd**2)``.
    Without simulated conditions the offset falls back to ``scale**2 * var(intact[:, d])``.
    Values are floored at ``floor`` times the largest entry of the dimension (and at 1e-300).

    Parameters
    ----------
    intact : array of shape (K, 3)
    vectors : array of shape (3, r, K)
    sim_outcomes : array of shape (M, K, 3)
    scale : float, default=2.0
    var : float or array of shape (3, r + 1), optional
        Explicit variance (overrides the rule above); must be finite and > 0.
    floor : float, default=1e-12

    Returns
    -------
    ndarray of shape (3, r + 1)
    """
    intact, vectors = check_basis(intact, vectors)
    r = vectors.shape[1]
    if var is not None:
        out = np.broadcast_to(np.asarray(var, dtype=float), (D_OUT, r + 1)).copy()
        if np.any(~np.isfinite(out)) or np.any(out <= 0):
            raise ValueError(f"coefficient prior variance must be finite and > 0; got {var}")
        return out
    if not np.isfinite(scale) or scale <= 0:
        raise ValueError(f"scale must be > 0; got {scale}")
    sim = np.asarray(sim_outcomes, dtype=float)
    coef = condition_coefficients(intact, vectors, sim)[1:]  # (M, 3, R)
    out = np.zeros((D_OUT, r + 1))
    if coef.shape[0]:
        out[:, :r] = np.mean(coef[:, :, :r] ** 2, axis=0)
        out[:, r] = np.mean((sim - intact[None]) ** 2, axis=(0, 1))
    else:
        out[:, r] = np.var(intact, axis=0)
    out *= scale**2
    top = np.maximum(out.max(axis=1, keepdims=True), 1e-300)
    return np.maximum(out, np.maximum(floor * top, 1e-300))


def solve_coefficients(
    A_sum: np.ndarray,
    b_sum: np.ndarray,
    prior_var: np.ndarray,
    prior_mean: np.ndarray | None = None,
) -> np.ndarray:
    """Posterior mean of the coefficients given summed statistics; batched over leading axes.

    ``alpha = (A_sum + Lambda^-1)^-1 (b_sum + Lambda^-1 m)`` per dimension.

    Parameters
    ----------
    A_sum : array of shape (..., 3, R, R)
        Sum of the members' ``BlockStats.A``.
    b_sum : array of shape (..., 3, R)
        Sum of the members' ``BlockStats.b``.
    prior_var : array of shape (3, R)
        Diagonal prior variance ``Lambda``.
    prior_mean : array of shape (..., 3, R), optional
        Prior mean ``m`` (default 0).

    Returns
    -------
    ndarray of shape (..., 3, R)
    """
    prec = 1.0 / np.asarray(prior_var, dtype=float)
    R = prec.shape[-1]
    P = A_sum + prec[..., :, None] * np.eye(R)
    rhs = b_sum if prior_mean is None else b_sum + prec * prior_mean
    return np.linalg.solve(P, rhs[..., None])[..., 0]


class CoefficientFit:
    """Incremental GLS fit of one cluster's coefficients under fixed kernels.

    Keeps ``sum_e A_e`` and ``sum_e b_e`` of the member experiences (statistics from
    :meth:`~clusterte.priors.ExperienceBlocks.stats` under the cluster's kernels), so
    :meth:`add` and :meth:`remove` are O(R^2) and :attr:`alpha` one small solve per
    dimension.

    Parameters
    ----------
    stats : BlockStats
        Statistics of all E experiences (``A`` (E, 3, R, R), ``b`` (E, 3, R), ...).
    prior_var : array of shape (3, R)
        Diagonal coefficient prior variance.
    prior_mean : array of shape (3, R), optional
        Coefficient prior mean (default 0).
    members : iterable of int, optional
        Indices (into ``stats``) of the initial members.

    Attributes
    ----------
    A_sum : ndarray of shape (3, R, R)
    b_sum : ndarray of shape (3, R)
    members : set of int
    """

    def __init__(
        self,
        stats: BlockStats,
        prior_var: np.ndarray,
        prior_mean: np.ndarray | None = None,
        members: Iterable[int] = (),
    ) -> None:
        self.stats = stats
        R = stats.A.shape[-1]
        self.prior_var = np.asarray(prior_var, dtype=float)
        self.prior_mean = np.zeros((D_OUT, R)) if prior_mean is None else np.asarray(prior_mean)
        self.A_sum = np.zeros((D_OUT, R, R))
        self.b_sum = np.zeros((D_OUT, R))
        self.members: set[int] = set()
        for e in members:
            self.add(e)

    def add(self, e: int) -> None:
        """Add experience ``e``; ``ValueError`` if it is already a member."""
        e = int(e)
        if e in self.members:
            raise ValueError(f"experience {e} already a member")
        self.members.add(e)
        self.A_sum += self.stats.A[e]
        self.b_sum += self.stats.b[e]

    def remove(self, e: int) -> None:
        """Remove experience ``e``; ``ValueError`` if it is not a member."""
        e = int(e)
        if e not in self.members:
            raise ValueError(f"experience {e} is not a member")
        self.members.remove(e)
        self.A_sum -= self.stats.A[e]
        self.b_sum -= self.stats.b[e]

    @property
    def alpha(self) -> np.ndarray:
        """Current posterior-mean coefficients, shape (3, R)."""
        return solve_coefficients(self.A_sum, self.b_sum, self.prior_var, self.prior_mean)

    def loglik(self, e: int | np.ndarray, alpha: np.ndarray | None = None) -> np.ndarray:
        """GP log marginal of experience(s) ``e`` under ``alpha``.

        Parameters
        ----------
        e : int or int array of shape (n,)
        alpha : array of shape (3, R), optional
            Default: the current fit :attr:`alpha`.

        Returns
        -------
        float ndarray of shape () or (n,)
        """
        a = self.alpha if alpha is None else alpha
        st = self.stats
        return loglik_from_stats(st.A[e], st.b[e], st.s[e], st.c[e], a)


def condition_logliks(
    stats: BlockStats, cond_alpha: np.ndarray, prior_var: np.ndarray | None = None
) -> np.ndarray:
    """Log marginal of each experience under each condition's prior.

    * ``prior_var is None`` (plug-in): the GP log marginal with the prior mean fixed at the
      condition, ``log N(r_e; Phi_e a_m, K_e)``.
    * ``prior_var`` = ``Lambda`` (marginal): the coefficients are integrated over their
      prior ``N(a_m, Lambda)`` centred on the condition, ``log N(r_e; Phi_e a_m, K_e + Phi_e
      Lambda Phi_e^T)`` -- the Dirichlet-process predictive of a new cluster whose base
      measure is centred on condition ``m``. By Woodbury, with ``P = A_e + Lambda^-1`` and
      ``b' = b_e - A_e a_m``: quad = ``s' - b'^T P^-1 b'`` and ``log|K_e + Phi Lambda
      Phi^T| = log|K_e| + log|Lambda| + log|P|``.

    Parameters
    ----------
    stats : BlockStats
        Statistics of E experiences under the kernels to score with.
    cond_alpha : array of shape (M + 1, 3, R)
        The conditions' coefficients (:func:`condition_coefficients`).
    prior_var : array of shape (3, R), optional
        Coefficient prior variance (marginal rule); None = plug-in.

    Returns
    -------
    ndarray of shape (E, M + 1)
    """
    A, b, s, c = stats.A[:, None], stats.b[:, None], stats.s[:, None], stats.c[:, None]
    plug = loglik_from_stats(A, b, s, c, cond_alpha[None])  # (E, M + 1)
    if prior_var is None:
        return plug
    lam = np.asarray(prior_var, dtype=float)
    R = lam.shape[-1]
    P = stats.A + (1.0 / lam)[:, :, None] * np.eye(R)  # (E, 3, R, R)
    Pinv = np.linalg.inv(P)
    _, logdetP = np.linalg.slogdet(P)  # (E, 3)
    bp = stats.b[:, None] - np.einsum("edij,mdj->emdi", stats.A, cond_alpha)  # (E, M+1, 3, R)
    fit = np.einsum("emdi,edij,emdj->em", bp, Pinv, bp)
    extra = logdetP.sum(axis=1) + np.log(lam).sum()  # (E,)
    return plug + 0.5 * fit - 0.5 * extra[:, None]


def collapsed_loglik_from_sums(
    sum_A: np.ndarray,
    sum_b: np.ndarray,
    sum_s: np.ndarray,
    sum_c: np.ndarray,
    center: np.ndarray,
    prior_prec_eye: np.ndarray,
    log_det_prior_var: np.ndarray,
) -> float:
    """:func:`collapsed_loglik` from the members' summed statistics (the sampler's form).

    ``sum_A`` (3, R, R), ``sum_b`` (3, R), ``sum_s``, ``sum_c`` (3,), ``center`` (3, R),
    ``prior_prec_eye`` = ``diag(1 / Lambda_d)`` stacked (3, R, R), ``log_det_prior_var`` =
    ``log|Lambda_d|`` (3,).
    """
    P = sum_A + prior_prec_eye
    bp = sum_b - np.einsum("dij,dj->di", sum_A, center)
    sol = np.linalg.solve(P, bp[:, :, None])[:, :, 0]
    quad = (
        sum_s
        - 2.0 * np.sum(center * sum_b, axis=1)
        + np.einsum("di,dij,dj->d", center, sum_A, center)
    )
    quad -= np.sum(bp * sol, axis=1)
    _, logdet_p = np.linalg.slogdet(P)
    return float(-0.5 * np.sum(quad + sum_c + logdet_p + log_det_prior_var))


def collapsed_loglik(stats: BlockStats, prior_var: np.ndarray, prior_mean: np.ndarray) -> float:
    """Joint log marginal of a group of experiences sharing one cluster's kernels, with the
    coefficients integrated over their prior ``N(prior_mean, diag(prior_var))``.

    ``log N(r; Phi m, blockdiag(K_e) + Phi Lambda Phi^T)`` over the pooled residuals ``r``
    and designs ``Phi`` of the group (the Dirichlet-process sampler's split / merge score).

    Parameters
    ----------
    stats : BlockStats
        Statistics of the group's G experiences (``A`` (G, 3, R, R), ...).
    prior_var : array of shape (3, R)
    prior_mean : array of shape (3, R)

    Returns
    -------
    float
    """
    lam = np.asarray(prior_var, dtype=float)
    prec_eye = (1.0 / lam)[:, :, None] * np.eye(lam.shape[-1])
    return collapsed_loglik_from_sums(
        stats.A.sum(axis=0),
        stats.b.sum(axis=0),
        stats.s.sum(axis=0),
        stats.c.sum(axis=0),
        np.asarray(prior_mean, dtype=float),
        prec_eye,
        np.log(lam).sum(axis=1),
    )
