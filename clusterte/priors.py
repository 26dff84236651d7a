"""Cluster GP priors: basis-coefficient regression, the new-cluster prior, the saved model.

Pure numpy / scipy. Shapes: ``K`` policies, ``q`` input features, ``r`` basis rank,
``R = r + 1`` coefficients per output dimension (``r`` basis weights and an offset),
``M`` simulated conditions, ``E`` experiences, 3 output dimensions ``(dx, dy, dyaw)``.

A cluster's prior mean for output dimension ``d`` over all policies is (seed eq. 23)::

    mu_d = intact[:, d] + alpha[d, :r] @ vectors[d] + alpha[d, r]

and each dimension has its own :class:`~clusterte.gp.Kernel`. The experiences of a cluster
are independent GP blocks sharing that kernel (seed Fig. 1), so every quantity needed to fit
``alpha`` or to score an experience reduces to per-experience sufficient statistics of the
whitened design ``Phi_e`` and residual ``r_e = y_e - intact[p_e]`` (see
:class:`BlockStats`); adding or removing an experience is an add / subtract.

Coefficient prior (the "regularised least squares" of DESIGN §4): ``alpha_d ~ N(m_d, diag(
lambda_d))``. The prior mean ``m_d`` is the basis projection of the cluster's *source*
condition (``0`` = intact, i.e. ``m_d = 0``; see :func:`condition_coefficients`). The prior
variance, by default (:func:`coefficient_prior_variance`), is the empirical second moment of
the simulated conditions' own coefficients times ``scale**2``: for SVD basis vectors this is
``scale**2 * s_dj**2 / M``, so strong basis directions are cheap and directions the
simulator barely uses are shrunk to zero; the offset gets ``scale**2`` times the mean squared
shift. The posterior mean (the GLS / MAP estimate) is::

    alpha_d = (sum_e Phi_e^T K_e^-1 Phi_e + Lambda_d^-1)^-1 (sum_e Phi_e^T K_e^-1 r_e + Lambda_d^-1 m_d)
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import tempfile
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from clusterte.gp import Kernel

__all__ = [
    "BlockStats",
    "ClusterModel",
    "ClusterPrior",
    "CoefficientFit",
    "Experience",
    "ExperienceBlocks",
    "as_experiences",
    "coefficient_prior_variance",
    "condition_coefficients",
    "condition_logliks",
    "design_matrix",
    "fit_coefficients",
    "loglik_from_stats",
    "new_cluster_prior",
    "prior_mean",
    "solve_coefficients",
]

D_OUT = 3
_LOG_2PI = float(np.log(2.0 * np.pi))
_SQRT5 = float(np.sqrt(5.0))
MODEL_FORMAT = 1


# ------------------------------------------------------------------------- experiences


@dataclass(frozen=True, eq=False)
class Experience:
    """One robot's adaptation episode.

    Attributes
    ----------
    id : str
        Unique experience id.
    policy_ids : int array of shape (n,)
        Executed repertoire policies, in step order.
    outcomes : float array of shape (n, 3)
        Observed (dx, dy, dyaw) of each step.
    """

    id: str
    policy_ids: np.ndarray
    outcomes: np.ndarray

    def __post_init__(self) -> None:
        p = np.asarray(self.policy_ids, dtype=np.int64).reshape(-1)
        y = np.asarray(self.outcomes, dtype=float)
        if y.ndim != 2 or y.shape != (p.shape[0], D_OUT):
            raise ValueError(
                f"experience {self.id!r}: outcomes must have shape ({p.shape[0]}, {D_OUT}); "
                f"got {y.shape}"
            )
        if not np.all(np.isfinite(y)):
            raise ValueError(f"experience {self.id!r}: outcomes contain non-finite values")
        object.__setattr__(self, "id", str(self.id))
        object.__setattr__(self, "policy_ids", p)
        object.__setattr__(self, "outcomes", y)

    @property
    def n(self) -> int:
        """Number of observations."""
        return int(self.policy_ids.shape[0])


def _get(item: Any, names: Sequence[str]) -> Any:
    for name in names:
        if isinstance(item, Mapping) and name in item:
            return item[name]
        if hasattr(item, name):
            return getattr(item, name)
    return None


def as_experiences(items: Iterable[Any]) -> list[Experience]:
    """Coerce experiences given as :class:`Experience`, objects / mappings with
    ``policy_ids`` and ``outcomes`` (and ``experience_id`` or ``id``), ``(id, policy_ids,
    outcomes)`` triples or ``(policy_ids, outcomes)`` pairs (id = position). Ids must be unique.
    """
    out: list[Experience] = []
    for pos, item in enumerate(items):
        if isinstance(item, Experience):
            exp = item
        elif isinstance(item, tuple | list) and len(item) in (2, 3):
            eid = item[0] if len(item) == 3 else pos
            exp = Experience(str(eid), item[-2], item[-1])
        else:
            p, y = _get(item, ("policy_ids",)), _get(item, ("outcomes",))
            if p is None or y is None:
                raise TypeError(f"experience {pos}: need policy_ids and outcomes; got {item!r}")
            eid = _get(item, ("experience_id", "id", "exp_id"))
            exp = Experience(str(pos if eid is None else eid), p, y)
        out.append(exp)
    ids = [e.id for e in out]
    if len(set(ids)) != len(ids):
        dup = sorted({i for i in ids if ids.count(i) > 1})[:5]
        raise ValueError(f"duplicate experience ids: {dup}")
    return out


# ------------------------------------------------------------------ basis and design


def _check_basis(intact: np.ndarray, vectors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    intact = np.asarray(intact, dtype=float)
    vectors = np.asarray(vectors, dtype=float)
    if intact.ndim != 2 or intact.shape[1] != D_OUT:
        raise ValueError(f"intact must have shape (K, {D_OUT}); got {intact.shape}")
    K = intact.shape[0]
    if vectors.ndim != 3 or vectors.shape[0] != D_OUT or vectors.shape[2] != K:
        raise ValueError(f"vectors must have shape ({D_OUT}, r, {K}); got {vectors.shape}")
    return intact, vectors


def design_matrix(vectors: np.ndarray, policy_ids: np.ndarray) -> np.ndarray:
    """Regression design ``Phi`` of shape (3, n, r + 1): basis values at the policies, then 1."""
    vectors = np.asarray(vectors, dtype=float)
    p = np.asarray(policy_ids, dtype=np.int64)
    V = np.moveaxis(vectors[:, :, p], 1, -1)  # (3, ..., r)
    return np.concatenate([V, np.ones((*V.shape[:-1], 1))], axis=-1)


def prior_mean(alpha: np.ndarray, intact: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    """Prior mean (K, 3) of coefficients ``alpha`` (3, r + 1) over all policies."""
    intact, vectors = _check_basis(intact, vectors)
    alpha = np.asarray(alpha, dtype=float)
    r = vectors.shape[1]
    if alpha.shape != (D_OUT, r + 1):
        raise ValueError(f"alpha must have shape ({D_OUT}, {r + 1}); got {alpha.shape}")
    shift = np.einsum("dj,djk->kd", alpha[:, :r], vectors) + alpha[:, r]
    return intact + shift


def condition_coefficients(
    intact: np.ndarray, vectors: np.ndarray, sim_outcomes: np.ndarray
) -> np.ndarray:
    """Basis coefficients of the simulated conditions, shape (M + 1, 3, r + 1).

    Row 0 is the intact condition (all zeros). Row ``m >= 1`` projects the shift
    ``sim_outcomes[m - 1] - intact`` on the basis (least squares on ``vectors[d]^T``; for
    orthonormal SVD vectors these are ``u_mj s_j``), and the offset is the mean of what the
    basis leaves. Exact when the shift lies in the basis span (e.g. a full-rank SVD of these
    shifts).
    """
    intact, vectors = _check_basis(intact, vectors)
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
    """Diagonal prior variance ``Lambda`` of the coefficients, shape (3, r + 1).

    If ``var`` is given it is used as is (scalar or (3, r + 1)). Otherwise basis weight
    ``j`` of dimension ``d`` gets ``scale**2 * mean_m(a_mdj**2)``, the second moment of the
    simulated conditions' coefficients (:func:`condition_coefficients`; ``= scale**2 *
    s_dj**2 / M`` for an SVD basis of those shifts), and the offset gets ``scale**2 *
    mean_{m,k}(shift_mkd**2)``. Without simulated conditions the offset falls back to
    ``scale**2 * var(intact[:, d])``. Values are floored at ``floor`` times the largest
    entry of the dimension (and at 1e-300).
    """
    intact, vectors = _check_basis(intact, vectors)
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


# ------------------------------------------------------------ batched kernel algebra


def _gram_batched(kernel: Kernel, D2: np.ndarray) -> np.ndarray:
    """``k(X_b, X_b) + noise I`` for a stack; ``D2`` (B, n, n, q) squared differences.

    Same formulas as :func:`clusterte.gp.kernel_matrix` (checked in the tests).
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
    (:func:`design_matrix`) and ``r_e = y_e - intact[p_e]``:

    Attributes
    ----------
    A : (E, 3, R, R)  ``Phi_e^T K_e^-1 Phi_e``
    b : (E, 3, R)     ``Phi_e^T K_e^-1 r_e``
    s : (E, 3)        ``r_e^T K_e^-1 r_e``
    c : (E, 3)        ``log|K_e| + n_e log(2 pi)``

    so that the GP log marginal of experience ``e`` under coefficients ``a`` is
    ``-1/2 (s - 2 a.b + a^T A a + c)`` per dimension (:func:`loglik_from_stats`).
    """

    A: np.ndarray
    b: np.ndarray
    s: np.ndarray
    c: np.ndarray

    def subset(self, idx: np.ndarray) -> BlockStats:
        """Statistics of the experiences ``idx`` only."""
        return BlockStats(self.A[idx], self.b[idx], self.s[idx], self.c[idx])


def loglik_from_stats(
    A: np.ndarray, b: np.ndarray, s: np.ndarray, c: np.ndarray, alpha: np.ndarray
) -> np.ndarray:
    """GP log marginal summed over the 3 dimensions; broadcasts over leading axes.

    ``A`` (..., 3, R, R), ``b`` (..., 3, R), ``s``, ``c`` (..., 3), ``alpha`` (..., 3, R).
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
    experiences : list of :class:`Experience` (or anything :func:`as_experiences` takes)
    features : (K, q) GP input features of the policies
    intact : (K, 3) intact outcomes (the baseline ``x0``)
    vectors : (3, r, K) basis vectors
    """

    def __init__(
        self,
        experiences: Sequence[Any],
        features: np.ndarray,
        intact: np.ndarray,
        vectors: np.ndarray,
    ) -> None:
        self.experiences = as_experiences(experiences)
        intact, vectors = _check_basis(intact, vectors)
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
        return [e.id for e in self.experiences]

    def stats(self, kernels: Sequence[Kernel]) -> BlockStats:
        """Sufficient statistics of every experience under ``kernels`` (one per dimension)."""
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

    def residual_blocks(
        self, members: Sequence[int], alpha: np.ndarray, d: int
    ) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """Inputs and residuals ``y - mu`` (dimension ``d``, coefficients ``alpha`` (3, R))
        of the (non-empty) member experiences, as lists for :func:`clusterte.gp.fit_kernel`.
        """
        X_blocks, r_blocks = [], []
        a = np.asarray(alpha, dtype=float)[d]
        for i in members:
            e = self.experiences[int(i)]
            if e.n == 0:
                continue
            phi = design_matrix(self.vectors, e.policy_ids)[d]  # (n, R)
            X_blocks.append(self.features[e.policy_ids])
            r_blocks.append(e.outcomes[:, d] - self.intact[e.policy_ids, d] - phi @ a)
        return X_blocks, r_blocks


# --------------------------------------------------------------- coefficient fitting


def solve_coefficients(
    A_sum: np.ndarray,
    b_sum: np.ndarray,
    prior_var: np.ndarray,
    prior_mean: np.ndarray | None = None,
) -> np.ndarray:
    """Posterior mean of the coefficients given summed statistics; batched over leading axes.

    ``alpha = (A_sum + Lambda^-1)^-1 (b_sum + Lambda^-1 m)`` per dimension, with
    ``A_sum`` (..., 3, R, R), ``b_sum`` (..., 3, R), ``prior_var`` ``Lambda`` (3, R) diagonal
    and ``prior_mean`` ``m`` (..., 3, R) (default 0). Returns (..., 3, R).
    """
    prec = 1.0 / np.asarray(prior_var, dtype=float)
    R = prec.shape[-1]
    P = A_sum + prec[..., :, None] * np.eye(R)
    rhs = b_sum if prior_mean is None else b_sum + prec * prior_mean
    return np.linalg.solve(P, rhs[..., None])[..., 0]


class CoefficientFit:
    """Incremental GLS fit of one cluster's coefficients under fixed kernels.

    Keeps ``sum_e A_e`` and ``sum_e b_e`` of the member experiences (statistics from
    :meth:`ExperienceBlocks.stats` under the cluster's kernels), so :meth:`add` and
    :meth:`remove` are O(R^2) and :attr:`alpha` one small solve per dimension.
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
        e = int(e)
        if e in self.members:
            raise ValueError(f"experience {e} already a member")
        self.members.add(e)
        self.A_sum += self.stats.A[e]
        self.b_sum += self.stats.b[e]

    def remove(self, e: int) -> None:
        e = int(e)
        if e not in self.members:
            raise ValueError(f"experience {e} is not a member")
        self.members.remove(e)
        self.A_sum -= self.stats.A[e]
        self.b_sum -= self.stats.b[e]

    @property
    def alpha(self) -> np.ndarray:
        """Current posterior-mean coefficients (3, R)."""
        return solve_coefficients(self.A_sum, self.b_sum, self.prior_var, self.prior_mean)

    def loglik(self, e: int | np.ndarray, alpha: np.ndarray | None = None) -> np.ndarray:
        """GP log marginal of experience(s) ``e`` under ``alpha`` (default: current fit)."""
        a = self.alpha if alpha is None else alpha
        st = self.stats
        return loglik_from_stats(st.A[e], st.b[e], st.s[e], st.c[e], a)


def fit_coefficients(
    experiences: Sequence[Any],
    features: np.ndarray,
    intact: np.ndarray,
    vectors: np.ndarray,
    kernels: Sequence[Kernel],
    prior_var: np.ndarray,
    prior_mean: np.ndarray | None = None,
) -> np.ndarray:
    """GLS / MAP coefficients (3, r + 1) of a cluster's pooled experiences.

    Experiences are independent blocks with covariance ``k(X_e, X_e) + noise I`` of the
    cluster's kernel (one per dimension); ``alpha_d = (sum_e Phi_e^T K_e^-1 Phi_e +
    Lambda_d^-1)^-1 (sum_e Phi_e^T K_e^-1 r_e + Lambda_d^-1 m_d)`` with ``r_e = y_e -
    intact[p_e]``, ``Lambda = prior_var`` (3, r + 1) and ``m = prior_mean`` (default 0).
    For incremental updates use :class:`CoefficientFit` on :meth:`ExperienceBlocks.stats`.
    """
    blocks = ExperienceBlocks(experiences, features, intact, vectors)
    st = blocks.stats(kernels)
    return solve_coefficients(st.A.sum(0), st.b.sum(0), prior_var, prior_mean)


# ------------------------------------------------------------------ cluster priors


@dataclass(eq=False)
class ClusterPrior:
    """One cluster's GP prior.

    Attributes
    ----------
    alpha : (3, r + 1) coefficients per output dimension (``r`` basis weights, offset)
    kernels : tuple of 3 :class:`~clusterte.gp.Kernel`, one per output dimension
    weight : N_c / N
    members : ids of the member experiences
    source : index of the condition the cluster was seeded from / centred on
        (0 = intact, m >= 1 = ``sim_outcomes[m - 1]``), or None
    """

    alpha: np.ndarray
    kernels: tuple[Kernel, ...]
    weight: float = 0.0
    members: tuple[str, ...] = ()
    source: int | None = None

    def __post_init__(self) -> None:
        self.alpha = np.asarray(self.alpha, dtype=float)
        if self.alpha.ndim != 2 or self.alpha.shape[0] != D_OUT:
            raise ValueError(f"alpha must have shape ({D_OUT}, r + 1); got {self.alpha.shape}")
        self.kernels = tuple(self.kernels)
        if len(self.kernels) != D_OUT or not all(isinstance(k, Kernel) for k in self.kernels):
            raise ValueError(f"need {D_OUT} Kernel objects; got {self.kernels!r}")
        self.members = tuple(str(m) for m in self.members)
        self.weight = float(self.weight)
        self.source = None if self.source is None else int(self.source)

    @property
    def rank(self) -> int:
        return int(self.alpha.shape[1] - 1)

    def mean(self, intact: np.ndarray, vectors: np.ndarray) -> np.ndarray:
        """Prior mean over all policies, (K, 3)."""
        return prior_mean(self.alpha, intact, vectors)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, ClusterPrior):
            return NotImplemented
        return (
            np.array_equal(self.alpha, other.alpha)
            and self.kernels == other.kernels
            and self.weight == other.weight
            and self.members == other.members
            and self.source == other.source
        )

    __hash__ = None  # type: ignore[assignment]


def condition_logliks(
    stats: BlockStats, cond_alpha: np.ndarray, prior_var: np.ndarray | None = None
) -> np.ndarray:
    """Log marginal (E, M + 1) of each experience under each condition's prior.

    ``cond_alpha`` (M + 1, 3, R) are the conditions' coefficients
    (:func:`condition_coefficients`); the kernels are those ``stats`` was computed for.

    * ``prior_var is None`` (plug-in): the GP log marginal with the prior mean fixed at the
      condition, ``log N(r_e; Phi_e a_m, K_e)``.
    * ``prior_var`` = ``Lambda`` (3, R) (marginal): the coefficients are integrated over
      their prior ``N(a_m, Lambda)`` centred on the condition, ``log N(r_e; Phi_e a_m, K_e +
      Phi_e Lambda Phi_e^T)`` -- the Dirichlet-process predictive of a new cluster whose base
      measure is centred on condition ``m``. By Woodbury, with ``P = A_e + Lambda^-1`` and
      ``b' = b_e - A_e a_m``: quad = ``s' - b'^T P^-1 b'`` and ``log|K_e + Phi Lambda
      Phi^T| = log|K_e| + log|Lambda| + log|P|``.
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


def new_cluster_prior(
    experience: Any,
    features: np.ndarray,
    intact: np.ndarray,
    vectors: np.ndarray,
    sim_outcomes: np.ndarray,
    default_kernels: Sequence[Kernel],
    prior_var: np.ndarray | None = None,
) -> tuple[ClusterPrior, float]:
    """Prior of a new cluster opened by one experience (seed §3.4).

    Candidates are the intact outcome (condition 0) and the ``M`` simulated conditions
    (``m >= 1`` = ``sim_outcomes[m - 1]``), each represented in the basis
    (:func:`condition_coefficients`). The winner is the condition with the highest GP log
    marginal of the experience (summed over the 3 dimensions) under ``default_kernels``
    (:func:`condition_logliks`: plug-in if ``prior_var`` is None, else with the coefficients
    integrated over ``N(a_m, prior_var)``, the rule the DP sampler uses by default).

    Returns
    -------
    prior : ClusterPrior
        ``alpha`` = the winner's coefficients, ``kernels`` = ``default_kernels``,
        ``source`` = winner index, ``members`` = (experience id,), ``weight`` = 1.
    loglik : float
        The winner's log marginal (the DP's new-cluster likelihood).
    """
    blocks = ExperienceBlocks([experience], features, intact, vectors)
    cond = condition_coefficients(blocks.intact, blocks.vectors, sim_outcomes)
    ll = condition_logliks(blocks.stats(default_kernels), cond, prior_var)[0]
    m = int(np.argmax(ll))
    prior = ClusterPrior(
        alpha=cond[m].copy(),
        kernels=tuple(default_kernels),
        weight=1.0,
        members=(blocks.experiences[0].id,),
        source=m,
    )
    return prior, float(ll[m])


# ------------------------------------------------------------------- cluster model


def _atomic_write(path: Path, data: bytes) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, Mapping):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating):
        return float(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj


@dataclass(eq=False)
class ClusterModel:
    """The clusters found by the Dirichlet-process sampler and their GP priors.

    Attributes
    ----------
    clusters : list of :class:`ClusterPrior` (largest first)
    rank : basis rank ``r``
    kernel_kind : kernel family used by the sampler
    feature_spec : JSON-able description of the GP input features (opaque here)
    repertoire_id : id / hash of the repertoire the policy ids refer to
    experience_ids : ids of all experiences the model was fitted on
    dp_alpha : DP concentration used
    trace : per-sweep records (``sweep``, ``log_prob``, ``n_clusters``, ``seconds``, ...)
    prior_var : (3, r + 1) coefficient prior variance used (or None)
    best_sweep : index of the sweep whose state this is (None if not from a sampler)
    config : JSON-able sampler configuration
    """

    clusters: list[ClusterPrior]
    rank: int
    kernel_kind: str = "matern52"
    feature_spec: Any = None
    repertoire_id: str | None = None
    experience_ids: list[str] = field(default_factory=list)
    dp_alpha: float = float("nan")
    trace: list[dict] = field(default_factory=list)
    prior_var: np.ndarray | None = None
    best_sweep: int | None = None
    config: dict = field(default_factory=dict)

    JSON_NAME = "model.json"
    NPZ_NAME = "model.npz"

    def __post_init__(self) -> None:
        self.clusters = list(self.clusters)
        self.rank = int(self.rank)
        self.experience_ids = [str(i) for i in self.experience_ids]
        for c in self.clusters:
            if c.alpha.shape != (D_OUT, self.rank + 1):
                raise ValueError(
                    f"cluster alpha shape {c.alpha.shape} != ({D_OUT}, {self.rank + 1})"
                )
        if self.prior_var is not None:
            self.prior_var = np.asarray(self.prior_var, dtype=float)

    @property
    def n_clusters(self) -> int:
        return len(self.clusters)

    @property
    def weights(self) -> np.ndarray:
        """(C,) cluster weights N_c / N."""
        return np.array([c.weight for c in self.clusters], dtype=float)

    @property
    def alphas(self) -> np.ndarray:
        """(C, 3, r + 1) coefficients."""
        return np.array([c.alpha for c in self.clusters]).reshape(-1, D_OUT, self.rank + 1)

    def prior_means(self, intact: np.ndarray, vectors: np.ndarray) -> np.ndarray:
        """(C, K, 3) prior means of all clusters over all policies."""
        intact, vectors = _check_basis(intact, vectors)
        if vectors.shape[1] != self.rank:
            raise ValueError(f"vectors have rank {vectors.shape[1]}, model rank {self.rank}")
        a = self.alphas
        r = self.rank
        shift = np.einsum("cdj,djk->ckd", a[:, :, :r], vectors) + a[:, None, :, r]
        return intact[None] + shift

    def assignment(self, experience_ids: Sequence[str] | None = None) -> np.ndarray:
        """Cluster index of each id (default :attr:`experience_ids`); -1 if in no cluster."""
        ids = self.experience_ids if experience_ids is None else [str(i) for i in experience_ids]
        where = {m: c for c, cl in enumerate(self.clusters) for m in cl.members}
        return np.array([where.get(i, -1) for i in ids], dtype=np.int64)

    # ------------------------------------------------------------------ persistence

    def save(self, directory: str | os.PathLike) -> Path:
        """Write ``model.json`` + ``model.npz`` into ``directory`` atomically (temp + rename).

        The npz is written first; the json (written last) records the npz's sha256, so a
        torn pair is detected by :meth:`load`.
        """
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        C, R = self.n_clusters, self.rank + 1
        q = self.clusters[0].kernels[0].q if C else 0
        arrays = {
            "alpha": self.alphas.reshape(C, D_OUT, R),
            "weight": self.weights,
            "lengthscales": np.array(
                [[k.lengthscales for k in c.kernels] for c in self.clusters], dtype=float
            ).reshape(C, D_OUT, q),
            "signal_var": np.array(
                [[k.signal_var for k in c.kernels] for c in self.clusters], dtype=float
            ).reshape(C, D_OUT),
            "noise_var": np.array(
                [[k.noise_var for k in c.kernels] for c in self.clusters], dtype=float
            ).reshape(C, D_OUT),
        }
        if self.prior_var is not None:
            arrays["prior_var"] = self.prior_var
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        npz_bytes = buf.getvalue()
        meta = {
            "format": MODEL_FORMAT,
            "npz_sha256": hashlib.sha256(npz_bytes).hexdigest(),
            "rank": self.rank,
            "q": q,
            "kernel_kind": self.kernel_kind,
            "feature_spec": self.feature_spec,
            "repertoire_id": self.repertoire_id,
            "experience_ids": self.experience_ids,
            "dp_alpha": self.dp_alpha,
            "best_sweep": self.best_sweep,
            "config": self.config,
            "trace": self.trace,
            "clusters": [
                {
                    "weight": c.weight,
                    "members": list(c.members),
                    "source": c.source,
                    "kernel_kinds": [k.kind for k in c.kernels],
                }
                for c in self.clusters
            ],
        }
        json_bytes = json.dumps(_jsonable(meta), indent=1, allow_nan=True).encode()
        _atomic_write(directory / self.NPZ_NAME, npz_bytes)
        _atomic_write(directory / self.JSON_NAME, json_bytes)
        return directory

    @classmethod
    def load(cls, directory: str | os.PathLike) -> ClusterModel:
        """Read a model written by :meth:`save`."""
        directory = Path(directory)
        meta = json.loads((directory / cls.JSON_NAME).read_text())
        if meta.get("format") != MODEL_FORMAT:
            raise ValueError(f"{directory}: unsupported model format {meta.get('format')!r}")
        npz_bytes = (directory / cls.NPZ_NAME).read_bytes()
        if hashlib.sha256(npz_bytes).hexdigest() != meta["npz_sha256"]:
            raise ValueError(f"{directory}: {cls.NPZ_NAME} does not match {cls.JSON_NAME}")
        with np.load(io.BytesIO(npz_bytes)) as z:
            arr = {k: z[k] for k in z.files}
        clusters = []
        for c, cm in enumerate(meta["clusters"]):
            kernels = tuple(
                Kernel(
                    cm["kernel_kinds"][d],
                    arr["lengthscales"][c, d],
                    float(arr["signal_var"][c, d]),
                    float(arr["noise_var"][c, d]),
                )
                for d in range(D_OUT)
            )
            clusters.append(
                ClusterPrior(
                    alpha=arr["alpha"][c],
                    kernels=kernels,
                    weight=float(arr["weight"][c]),
                    members=tuple(cm["members"]),
                    source=cm["source"],
                )
            )
        return cls(
            clusters=clusters,
            rank=meta["rank"],
            kernel_kind=meta["kernel_kind"],
            feature_spec=meta["feature_spec"],
            repertoire_id=meta["repertoire_id"],
            experience_ids=meta["experience_ids"],
            dp_alpha=meta["dp_alpha"],
            trace=meta["trace"],
            prior_var=arr.get("prior_var"),
            best_sweep=meta["best_sweep"],
            config=meta["config"],
        )

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, ClusterModel):
            return NotImplemented
        pv_eq = (self.prior_var is None and other.prior_var is None) or (
            self.prior_var is not None
            and other.prior_var is not None
            and np.array_equal(self.prior_var, other.prior_var)
        )
        return (
            self.clusters == other.clusters
            and self.rank == other.rank
            and self.kernel_kind == other.kernel_kind
            and _jsonable(self.feature_spec) == _jsonable(other.feature_spec)
            and self.repertoire_id == other.repertoire_id
            and self.experience_ids == other.experience_ids
            and (
                self.dp_alpha == other.dp_alpha
                or (np.isnan(self.dp_alpha) and np.isnan(other.dp_alpha))
            )
            and _jsonable(self.trace) == _jsonable(other.trace)
            and pv_eq
            and self.best_sweep == other.best_sweep
            and _jsonable(self.config) == _jsonable(other.config)
        )

    __hash__ = None  # type: ignore[assignment]
