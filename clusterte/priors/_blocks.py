"""Experience blocks: the design of the basis regression and per-experience GLS statistics.

Shapes: ``K`` policies, ``q`` GP input features, ``r`` basis rank, ``R = r + 1``
coefficients per output dimension, ``E`` experiences of ``n_e`` observations each.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from clusterte.basis import check_basis
from clusterte.gp import Kernel
from clusterte.priors._experience import D_OUT, as_experiences

__all__ = ["BlockStats", "ExperienceBlocks", "design_matrix", "loglik_from_stats"]

_LOG_2PI = float(np.log(2.0 * np.pi))
_SQRT5 = float(np.sqrt(5.0))


def design_matrix(vectors: np.ndarray, policy_ids: np.ndarray) -> np.ndarray:
    """Regression design ``Phi``: the basis values at the policies, then a column of ones.

    Parameters
    ----------
    vectors : array of shape (3, r, K)
        Basis vectors per output dimension.
    policy_ids : int array of shape (...)
        Policy indices, any shape (typically (n,) or (G, n)).

    Returns
    -------
    ndarray of shape (3, ..., r + 1)
    """
    vectors = np.asarray(vectors, dtype=float)
    p = np.asarray(policy_ids, dtype=np.int64)
    V = np.moveaxis(vectors[:, :, p], 1, -1)  # (3, ..., r)
    return np.concatenate([V, np.ones((*V.shape[:-1], 1))], axis=-1)


# ------------------------------------------------------------ batched kernel algebra


def _gram_batched(kernel: Kernel, D2: np.ndarray) -> np.ndarray:
    """``k(X_b, X_b) + noise I`` for a stack; ``D2`` (B, n, n, q) squared differences.

    Same formulas as :func:`clusterte.gp.kernel_matrix` (checked in the tests through
    :meth:`ExperienceBlocks.stats`).
    """
    r2 = D2 @ (1.0 / kernel.lengthscales**2)
    if kernel.kind == "se":
        r2 *= -0.5
        Kf = np.exp(r2, out=r2)
        Kf *= kernel.signal_var
    else:  # in place: s2 (1 + rr + rr^2 / 3) exp(-rr), rr = sqrt(5 r2)
        rr = np.sqrt(r2, out=r2)
        rr *= _SQRT5
        Kf = rr * rr
        Kf *= 1.0 / 3.0
        Kf += rr
        Kf += 1.0
        np.negative(rr, out=rr)
        Kf *= np.exp(rr, out=rr)
        Kf *= kernel.signal_var
    idx = np.arange(D2.shape[1])
    Kf[:, idx, idx] += kernel.noise_var
    return Kf


def _cholesky_batched(Kmat: np.ndarray) -> np.ndarray:
    """Batched lower Cholesky with a relative diagonal jitter fallback."""
    try:
        return np.linalg.cholesky(Kmat)
    except np.linalg.LinAlgError:
        pass
    idx = np.arange(Kmat.shape[1])
    scale = Kmat[:, idx, idx].mean(axis=1)
    for rel in (1e-10, 1e-8, 1e-6, 1e-4):
        K2 = Kmat.copy()
        K2[:, idx, idx] += rel * scale[:, None]
        try:
            return np.linalg.cholesky(K2)
        except np.linalg.LinAlgError:
            continue
    raise np.linalg.LinAlgError("kernel blocks not positive definite even with jitter")


def _forward_substitution(L: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Solve ``L Z = B`` for a stack of lower-triangular ``L`` (G, n, n), ``B`` (G, n, m)."""
    n = L.shape[1]
    Z = np.empty(B.shape)
    diag = np.diagonal(L, axis1=1, axis2=2)
    for i in range(n):
        acc = B[:, i, :]
        if i:
            acc = acc - (L[:, i : i + 1, :i] @ Z[:, :i, :])[:, 0, :]
        Z[:, i, :] = acc / diag[:, i, None]
    return Z


# -------------------------------------------------------------- sufficient statistics


@dataclass
class BlockStats:
    """Per-experience GLS sufficient statistics under one kernel per output dimension.

    With ``K_e = k(X_e, X_e) + noise I`` (that dimension's kernel), ``Phi_e`` the design
    (:func:`design_matrix`) and ``r_e = y_e - intact[p_e]``, per experience ``e`` and output
    dimension ``d``:

    Parameters
    ----------
    A : array of shape (E, 3, R, R)
        ``Phi_e^T K_e^-1 Phi_e``.
    b : array of shape (E, 3, R)
        ``Phi_e^T K_e^-1 r_e``.
    s : array of shape (E, 3)
        ``r_e^T K_e^-1 r_e``.
    c : array of shape (E, 3)
        ``log|K_e| + n_e log(2 pi)``.

    The GP log marginal of experience ``e`` under coefficients ``a`` is then
    ``-1/2 (s - 2 a.b + a^T A a + c)`` per dimension (:func:`loglik_from_stats`).
    """

    A: np.ndarray
    b: np.ndarray
    s: np.ndarray
    c: np.ndarray


def loglik_from_stats(
    A: np.ndarray, b: np.ndarray, s: np.ndarray, c: np.ndarray, alpha: np.ndarray
) -> np.ndarray:
    """GP log marginal summed over the 3 output dimensions; broadcasts over leading axes.

    Parameters
    ----------
    A : array of shape (..., 3, R, R)
    b : array of shape (..., 3, R)
    s : array of shape (..., 3)
    c : array of shape (..., 3)
        Statistics of :class:`BlockStats` (of one or many experiences).
    alpha : array of shape (..., 3, R)
        Coefficients of the prior mean.

    Returns
    -------
    ndarray of shape (...)
    """
    Aa = np.einsum("...ij,...j->...i", A, alpha)
    quad = s - 2.0 * np.einsum("...i,...i->...", alpha, b) + np.einsum("...i,...i->...", alpha, Aa)
    return -0.5 * np.sum(quad + c, axis=-1)


@dataclass
class _LengthGroup:
    idx: np.ndarray  # (G,) experience indices
    X: np.ndarray  # (G, n, q)
    D2: np.ndarray  # (G, n, n, q)
    Phi: np.ndarray  # (3, G, n, R)
    res: np.ndarray  # (3, G, n)


class ExperienceBlocks:
    """The kernel-independent arrays of a list of experiences, grouped by length.

    Experiences of equal length ``n`` are stacked into 3-D arrays so that kernel matrices,
    Cholesky factors and triangular solves are batched (no per-observation Python loop).

    Parameters
    ----------
    experiences : sequence of length E
        :class:`Experience` objects or anything :func:`as_experiences` takes; unique ids.
    features : array of shape (K, q)
        GP input features of the policies.
    intact : array of shape (K, 3)
        Intact outcomes (the baseline ``x0``).
    vectors : array of shape (3, r, K)
        Basis vectors.

    Attributes
    ----------
    experiences : list of E Experience
    features : ndarray of shape (K, q)
    intact : ndarray of shape (K, 3)
    vectors : ndarray of shape (3, r, K)
    K, q, rank, R, E : int
        Policies, features, basis rank ``r``, coefficients ``r + 1``, experiences.
    lengths : int ndarray of shape (E,)
        Observations per experience.
    groups : list
        Per distinct non-zero length ``n``, the experiences' indices ``idx`` (G,), inputs
        ``X`` (G, n, q), squared differences ``D2`` (G, n, n, q), designs ``Phi`` (3, G, n,
        R) and residuals ``res = y - intact[p]`` (3, G, n).

    Raises
    ------
    ValueError
        On inconsistent shapes or a policy id outside ``[0, K)``.
    """

    def __init__(
        self,
        experiences: Sequence[Any],
        features: np.ndarray,
        intact: np.ndarray,
        vectors: np.ndarray,
    ) -> None:
        self.experiences = as_experiences(experiences)
        intact, vectors = check_basis(intact, vectors)
        features = np.asarray(features, dtype=float)
        if features.ndim != 2 or features.shape[0] != intact.shape[0]:
            raise ValueError(
                f"features must have shape ({intact.shape[0]}, q); got {features.shape}"
            )
        self.features, self.intact, self.vectors = features, intact, vectors
        self.K, self.q = features.shape
        self.rank = int(vectors.shape[1])
        self.R = self.rank + 1
        self.E = len(self.experiences)
        for e in self.experiences:
            if e.n and (e.policy_ids.min() < 0 or e.policy_ids.max() >= self.K):
                raise ValueError(f"experience {e.id!r}: policy id out of range [0, {self.K})")
        self.lengths = np.array([e.n for e in self.experiences], dtype=np.int64)
        self.groups: list[_LengthGroup] = []
        for n in np.unique(self.lengths):
            if n == 0:
                continue
            idx = np.flatnonzero(self.lengths == n)
            P = np.stack([self.experiences[i].policy_ids for i in idx])  # (G, n)
            Y = np.stack([self.experiences[i].outcomes for i in idx])  # (G, n, 3)
            X = features[P]
            D2 = (X[:, :, None, :] - X[:, None, :, :]) ** 2
            Phi = design_matrix(vectors, P)  # (3, G, n, R)
            res = np.moveaxis(Y - intact[P], -1, 0)  # (3, G, n)
            self.groups.append(_LengthGroup(idx, X, D2, Phi, res))

    @property
    def ids(self) -> list[str]:
        """The E experience ids, in order."""
        return [e.id for e in self.experiences]

    def stats(self, kernels: Sequence[Kernel]) -> BlockStats:
        """Sufficient statistics of every experience under ``kernels``.

        Parameters
        ----------
        kernels : sequence of 3 Kernel
            One kernel per output dimension, each with ``q`` length scales.

        Returns
        -------
        BlockStats
            ``A`` (E, 3, R, R), ``b`` (E, 3, R), ``s`` (E, 3), ``c`` (E, 3); zeros for empty
            experiences.
        """
        if len(kernels) != D_OUT:
            raise ValueError(f"need {D_OUT} kernels; got {len(kernels)}")
        E, R = self.E, self.R
        A = np.zeros((E, D_OUT, R, R))
        b = np.zeros((E, D_OUT, R))
        s = np.zeros((E, D_OUT))
        c = np.zeros((E, D_OUT))
        for g in self.groups:
            n = g.D2.shape[1]
            for d, kern in enumerate(kernels):
                if kern.q != self.q:
                    raise ValueError(f"kernel has q={kern.q}, features have q={self.q}")
                L = _cholesky_batched(_gram_batched(kern, g.D2))
                rhs = np.concatenate([g.Phi[d], g.res[d][:, :, None]], axis=2)
                Z = _forward_substitution(L, rhs)  # (G, n, R + 1)
                Zp, zr = Z[:, :, :R], Z[:, :, R]
                A[g.idx, d] = np.swapaxes(Zp, 1, 2) @ Zp
                b[g.idx, d] = np.einsum("gnj,gn->gj", Zp, zr)
                s[g.idx, d] = np.einsum("gn,gn->g", zr, zr)
                logdet = 2.0 * np.log(np.diagonal(L, axis1=1, axis2=2)).sum(axis=1)
                c[g.idx, d] = logdet + n * _LOG_2PI
        return BlockStats(A, b, s, c)
