"""Gaussian processes over a finite repertoire of policies (RTE-style adaptation).

Pure numpy / scipy. Conventions: ``K`` candidate inputs (the repertoire), ``q`` input
features, ``n`` observations. One GP models ONE output dimension; the prior mean is an
arbitrary vector over the ``K`` candidates (e.g. the intact-robot outcome).

Hyperparameters live in log space, ``theta = [log l_1, ..., log l_q, log signal_var,
log noise_var]``, exactly like ``sklearn.gaussian_process`` kernels' ``theta``.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy.linalg.blas import dtrsv
from scipy.optimize import minimize

try:  # a scikit-learn dependency; optional here
    from threadpoolctl import threadpool_limits
except ImportError:  # pragma: no cover
    threadpool_limits = None

KernelKind = Literal["matern52", "se"]
KINDS = ("matern52", "se")
_LOG_2PI = float(np.log(2.0 * np.pi))
_SQRT5 = float(np.sqrt(5.0))

__all__ = [
    "KINDS",
    "GaussianProcess",
    "Blocks",
    "Kernel",
    "default_bounds",
    "default_theta",
    "fit_kernel",
    "kernel_matrix",
    "log_marginal_likelihood",
    "pack_blocks",
]


def _check_kind(kind: str) -> None:
    if kind not in KINDS:
        raise ValueError(f"unknown kernel kind {kind!r}; expected one of {KINDS}")


# ----------------------------------------------------------------------------- kernel


@dataclass(frozen=True, eq=False)
class Kernel:
    """Stationary ARD kernel plus i.i.d. Gaussian observation noise.

    Parameters
    ----------
    kind : {"matern52", "se"}
        Matern-5/2, ``k = s2 (1 + sqrt(5) r + 5 r^2 / 3) exp(-sqrt(5) r)``, or squared
        exponential, ``k = s2 exp(-r^2 / 2)``, with ``r^2 = sum_i (x_i - x'_i)^2 / l_i^2``.
    lengthscales : array-like of shape (q,)
        Positive ARD length scales ``l`` (stored as a read-only float array).
    signal_var : float
        Positive signal variance ``s2`` (the prior variance of the latent function).
    noise_var : float
        Positive observation-noise variance, added to the diagonal of observed points only.
    """

    kind: KernelKind
    lengthscales: np.ndarray
    signal_var: float
    noise_var: float

    def __post_init__(self) -> None:
        _check_kind(self.kind)
        ls = np.array(self.lengthscales, dtype=float)
        if ls.ndim != 1 or ls.size == 0:
            raise ValueError(
                f"lengthscales must have shape (q,), q >= 1; got {np.shape(self.lengthscales)}"
            )
        if not np.all(np.isfinite(ls)) or np.any(ls <= 0):
            raise ValueError(f"lengthscales must be finite and > 0; got {ls}")
        for name in ("signal_var", "noise_var"):
            v = getattr(self, name)
            if not np.isscalar(v) or not np.isfinite(v) or v <= 0:
                raise ValueError(f"{name} must be a finite scalar > 0; got {v!r}")
            object.__setattr__(self, name, float(v))
        ls.setflags(write=False)
        object.__setattr__(self, "lengthscales", ls)

    @property
    def q(self) -> int:
        """Input dimension."""
        return int(self.lengthscales.shape[0])

    @property
    def theta(self) -> np.ndarray:
        """Log-space hyperparameters, shape (q + 2,): [log l_1..l_q, log s2, log noise]."""
        return np.log(np.r_[self.lengthscales, self.signal_var, self.noise_var])

    @classmethod
    def from_theta(cls, kind: KernelKind, theta: np.ndarray) -> Kernel:
        """Inverse of :attr:`theta`; ``theta`` has shape (q + 2,) with q >= 1."""
        theta = np.asarray(theta, dtype=float)
        if theta.ndim != 1 or theta.shape[0] < 3:
            raise ValueError(f"theta must have shape (q + 2,) with q >= 1; got {theta.shape}")
        p = np.exp(theta)
        return cls(kind, p[:-2], float(p[-2]), float(p[-1]))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Kernel):
            return NotImplemented
        return self.kind == other.kind and np.array_equal(self.theta, other.theta)

    def __hash__(self) -> int:
        return hash((self.kind, self.theta.tobytes()))

    def __repr__(self) -> str:
        ls = np.array2string(self.lengthscales, precision=4)
        return (
            f"Kernel(kind={self.kind!r}, lengthscales={ls}, "
            f"signal_var={self.signal_var:.4g}, noise_var={self.noise_var:.4g})"
        )


def _as_inputs(X: np.ndarray, q: int, name: str = "X") -> np.ndarray:
    X = np.asarray(X, dtype=float)
    if X.ndim != 2 or X.shape[1] != q:
        raise ValueError(f"{name} must have shape (n, {q}); got {X.shape}")
    if not np.all(np.isfinite(X)):
        raise ValueError(f"{name} contains non-finite values")
    return X


def _k_of_r2(kind: str, r2: np.ndarray, signal_var: float) -> np.ndarray:
    """Kernel value from scaled squared distances (any shape)."""
    if kind == "se":
        return signal_var * np.exp(-0.5 * r2)
    r = _SQRT5 * np.sqrt(r2)
    return signal_var * (1.0 + r + r * r / 3.0) * np.exp(-r)


def kernel_matrix(kernel: Kernel, X1: np.ndarray, X2: np.ndarray) -> np.ndarray:
    """Noise-free covariance ``k(X1, X2)``.

    Parameters
    ----------
    kernel : Kernel
    X1 : array of shape (n1, q)
    X2 : array of shape (n2, q)

    Returns
    -------
    array of shape (n1, n2)
    """
    A = _as_inputs(X1, kernel.q, "X1") / kernel.lengthscales
    Bm = _as_inputs(X2, kernel.q, "X2") / kernel.lengthscales
    r2 = (A * A).sum(1)[:, None] + (Bm * Bm).sum(1)[None, :] - 2.0 * (A @ Bm.T)
    return _k_of_r2(kernel.kind, np.maximum(r2, 0.0), kernel.signal_var)


# ------------------------------------------------------------------- incremental GP


class GaussianProcess:
    """Exact GP posterior over a fixed finite candidate set, grown one observation at a time.

    The Cholesky factor ``L`` of ``k(X_obs, X_obs) + diag(noise)`` (n x n; each observation's
    noise is the kernel's ``noise_var`` unless :meth:`observe` is given its own) grows by one row
    per :meth:`observe` (a triangular solve, O(n^2)). Alongside it the solved cross
    covariance ``V = k(X_all, X_obs) L^-T`` (K x n, stored transposed) grows by one column
    (O(K n)), and the posterior mean ``m + V L^-1 r`` and variance ``s2 - rowsum(V^2)`` over
    all K candidates are updated in O(K). Hence :meth:`predict` costs O(K) and a run of n
    observations O(K n^2 / 2 + n^3 / 6), never an O(n^3) refactorisation per step.

    Parameters
    ----------
    kernel : Kernel
        Covariance and noise hyperparameters, with ``kernel.q == X_all.shape[1]``.
    X_all : array of shape (K, q)
        Inputs of the K candidates (the repertoire); observations refer to rows by index.
    prior_mean : array of shape (K,)
        Prior mean of the latent function at each candidate.
    """

    #: relative diagonal jitters tried, in order, when a new pivot is not positive
    JITTERS = (0.0, 1e-10, 1e-8, 1e-6)

    def __init__(self, kernel: Kernel, X_all: np.ndarray, prior_mean: np.ndarray) -> None:
        if not isinstance(kernel, Kernel):
            raise TypeError(f"kernel must be a Kernel; got {type(kernel).__name__}")
        X_all = _as_inputs(X_all, kernel.q, "X_all")
        prior_mean = np.asarray(prior_mean, dtype=float)
        if prior_mean.shape != (X_all.shape[0],):
            raise ValueError(
                f"prior_mean must have shape ({X_all.shape[0]},); got {prior_mean.shape}"
            )
        if not np.all(np.isfinite(prior_mean)):
            raise ValueError("prior_mean contains non-finite values")
        self.kernel = kernel
        self.X_all, self.prior_mean = X_all.copy(), prior_mean.copy()  # private, read-only
        self.X_all.setflags(write=False)
        self.prior_mean.setflags(write=False)
        self._Xs = X_all / kernel.lengthscales  # scaled inputs
        self.reset()

    @property
    def K(self) -> int:
        """Number of candidates."""
        return int(self.X_all.shape[0])

    @property
    def n_obs(self) -> int:
        """Number of observations so far."""
        return self._n

    @property
    def obs_idx(self) -> np.ndarray:
        """Observed candidate indices, shape (n_obs,), in observation order."""
        return self._idx[: self._n].copy()

    @property
    def chol(self) -> np.ndarray:
        """Lower Cholesky factor of ``k(X_obs, X_obs) + diag(noise)``, shape (n_obs, n_obs)."""
        return self._L[: self._n, : self._n].copy()

    def reset(self) -> None:
        """Forget all observations (back to the prior)."""
        self._n = 0
        self._grow(16)
        self._mean = self.prior_mean.copy()
        self._var = np.full(self.K, self.kernel.signal_var)
        self._logdet_half = 0.0  # sum(log diag L)
        self._quad = 0.0  # |L^-1 r|^2
        self.jitter = 0.0  # total diagonal jitter added so far

    def copy(self) -> GaussianProcess:
        """Independent copy (shares only the read-only kernel and inputs)."""
        new = object.__new__(GaussianProcess)
        new.__dict__.update(self.__dict__)
        for name in ("_L", "_Vt", "_a", "_idx", "_y", "_mean", "_var"):
            setattr(new, name, getattr(self, name).copy())
        return new

    def _grow(self, cap: int) -> None:
        n = self._n
        L, Vt = np.zeros((cap, cap)), np.zeros((cap, self.K))
        a, idx, y = np.zeros(cap), np.zeros(cap, dtype=np.int64), np.zeros(cap)
        if n:
            L[:n, :n], Vt[:n] = self._L[:n, :n], self._Vt[:n]
            a[:n], idx[:n], y[:n] = self._a[:n], self._idx[:n], self._y[:n]
        self._L, self._Vt, self._a, self._idx, self._y = L, Vt, a, idx, y

    def observe(self, i: int, y: float, noise_var: float | None = None) -> None:
        """Condition on a noisy observation ``y`` of the latent function at candidate ``i``.

        The same index may be observed any number of times.

        Parameters
        ----------
        i : int
            Candidate index in ``[0, K)``.
        y : float
            Observed value (latent function plus noise).
        noise_var : float, optional
            This observation's noise variance (e.g. a mean of several observations); default:
            the kernel's.

        Raises
        ------
        IndexError
            If ``i`` is not in ``[0, K)``.
        ValueError
            If ``y`` is not a finite scalar.
        numpy.linalg.LinAlgError
            If the new Cholesky pivot stays non-positive even with the largest jitter.
        """
        i = int(i)
        if not 0 <= i < self.K:
            raise IndexError(f"candidate index {i} out of range [0, {self.K})")
        y = float(y)
        if not np.isfinite(y):
            raise ValueError(f"observation must be finite; got {y}")
        n = self._n
        if n == self._L.shape[0]:
            self._grow(2 * n)
        diff = self._Xs - self._Xs[i]
        d2 = np.einsum("kj,kj->k", diff, diff)
        k_col = _k_of_r2(self.kernel.kind, d2, self.kernel.signal_var)  # (K,)
        noise = self.kernel.noise_var if noise_var is None else float(noise_var)
        if not (np.isfinite(noise) and noise >= 0):
            raise ValueError(f"noise_var must be >= 0; got {noise_var}")
        k_ii = self.kernel.signal_var + noise
        if n:
            L = self._L[:n, :n]
            l_row = dtrsv(L, k_col[self._idx[:n]], lower=1)  # L^-1 k(X_obs, x_i)
            base = k_ii - l_row @ l_row
        else:
            l_row = np.zeros(0)
            base = k_ii
        for rel in self.JITTERS:
            pivot = base + rel * k_ii
            if pivot > 1e-12 * k_ii:
                break
        else:
            raise np.linalg.LinAlgError(
                f"non-positive Cholesky pivot {base:.3g} at observation {n + 1} "
                f"(index {i}) even with jitter {self.JITTERS[-1]:g} * {k_ii:.3g}"
            )
        self.jitter += rel * k_ii
        d = np.sqrt(pivot)
        r = y - self.prior_mean[i]
        a_new = (r - l_row @ self._a[:n]) / d
        v_new = (k_col - l_row @ self._Vt[:n]) / d  # (K,)
        self._L[n, :n], self._L[n, n] = l_row, d
        self._Vt[n], self._a[n] = v_new, a_new
        self._idx[n], self._y[n] = i, y
        self._mean += v_new * a_new
        self._var -= v_new * v_new
        self._logdet_half += np.log(d)
        self._quad += a_new * a_new
        self._n = n + 1

    def predict(self) -> tuple[np.ndarray, np.ndarray]:
        """Posterior of the latent function at all candidates.

        Returns
        -------
        mean : array of shape (K,)
        var : array of shape (K,)
            Latent-function variance (observation noise NOT included), clipped at 0.
        """
        return self._mean.copy(), np.maximum(self._var, 0.0)

    def log_marginal(self) -> float:
        """Log marginal likelihood ``log p(y_1..y_n)`` of the observations so far (0 if none)."""
        return float(-0.5 * self._quad - self._logdet_half - 0.5 * self._n * _LOG_2PI)


# --------------------------------------------------- block-diagonal marginal likelihood


class _Group:
    """Blocks padded to a common size P: the theta-independent part of the likelihood.

    ``D2[k, b, i, j] = (X[b, i, k] - X[b, j, k])^2``, shape (q, B, P, P). Padded rows and
    columns of each covariance are set to the identity (with zero residual), so they add
    nothing. Also holds (B, P, P) scratch buffers: fresh arrays of this size are costly
    (page faults), so the hot path writes in place. Not thread-safe.
    """

    def __init__(self, Xs: list[np.ndarray], rs: list[np.ndarray]) -> None:
        sizes = [len(r) for r in rs]
        B, P, q = len(Xs), max(sizes), Xs[0].shape[1]
        self.padded = min(sizes) < P
        if self.padded:
            X, r, mask = np.zeros((B, P, q)), np.zeros((B, P)), np.zeros((B, P), dtype=bool)
            for b, (x, y) in enumerate(zip(Xs, rs, strict=True)):
                X[b, : len(y)], r[b, : len(y)], mask[b, : len(y)] = x, y, True
            pair = mask[:, :, None] & mask[:, None, :]
            self.pair = pair.astype(float)
            self.diag_mask = mask.astype(float)
            self.pad_diag = 1.0 - self.diag_mask  # identity on padded rows / columns
        else:
            X, r = np.stack(Xs), np.stack(rs)
        if not (np.all(np.isfinite(X)) and np.all(np.isfinite(r))):
            raise ValueError("blocks contain non-finite values")
        # per-feature slabs, combined elementwise: a BLAS gemv here would multithread and
        # slow down badly on a busy machine
        D2 = np.ascontiguousarray(np.moveaxis(X, -1, 0))  # (q, B, P)
        D2 = D2[:, :, :, None] - D2[:, :, None, :]
        D2 *= D2
        if self.padded:
            D2 *= self.pair
        self.D2, self.r = D2, r
        self.buf = [np.empty((B, P, P)) for _ in range(5)]
        self.Linv = np.zeros((B, P, P))  # strictly-upper part stays zero


class Blocks:
    """Independent blocks validated and packed for batched likelihood evaluation.

    Build with :func:`pack_blocks` once and pass in place of ``X_blocks`` (with
    ``r_blocks=None``) to :func:`log_marginal_likelihood` / :func:`fit_kernel` when
    evaluating many ``theta`` on the same data; packing costs about a third of one
    evaluation. Not thread-safe (holds scratch buffers).

    Attributes
    ----------
    q : int
        Input dimension.
    n_blocks : int
        Non-empty blocks.
    n_total : int
        Points over all blocks.
    theta0 : ndarray of shape (q + 2,)
        :func:`default_theta` of the data.
    """

    def __init__(self, groups: list[_Group], q: int, n_total: int, theta0: np.ndarray):
        self.groups, self.q, self.n_total, self.theta0 = groups, q, n_total, theta0
        self.n_blocks = sum(g.r.shape[0] for g in groups)

    def __repr__(self) -> str:
        return f"Blocks(n_blocks={self.n_blocks}, n_total={self.n_total}, q={self.q})"


def pack_blocks(
    X_blocks: list[np.ndarray], r_blocks: list[np.ndarray], slack: float = 0.25
) -> Blocks:
    """Validate blocks and stack them into groups whose sizes differ by a factor <= 1 + slack.

    Parameters
    ----------
    X_blocks : list of arrays of shape (n_e, q)
    r_blocks : list of arrays of shape (n_e,)
    slack : float, default=0.25
        A group holds sizes in ``[n_min, ceil(n_min (1 + slack))]``, zero-padded to its max.

    Returns
    -------
    Blocks
    """
    if len(X_blocks) != len(r_blocks):
        raise ValueError(f"got {len(X_blocks)} X blocks but {len(r_blocks)} r blocks")
    if len(X_blocks) == 0:
        raise ValueError("need at least one block")
    shape0 = np.shape(X_blocks[0])
    if len(shape0) != 2 or shape0[1] < 1:
        raise ValueError(f"X blocks must have shape (n_e, q) with q >= 1; got {shape0}")
    q = shape0[1]
    Xs, rs = [], []
    for e, (x, r) in enumerate(zip(X_blocks, r_blocks, strict=True)):
        x, r = np.asarray(x, dtype=float), np.asarray(r, dtype=float)
        if x.ndim != 2 or x.shape[1] != q:
            raise ValueError(f"X_blocks[{e}] must have shape (n_e, {q}); got {x.shape}")
        if r.shape != (x.shape[0],):
            raise ValueError(f"r_blocks[{e}] must have shape ({x.shape[0]},); got {r.shape}")
        if r.size:
            Xs.append(x)
            rs.append(r)
    if not Xs:
        raise ValueError("all blocks are empty")
    sizes = np.array([len(r) for r in rs])
    order = np.argsort(sizes, kind="stable")
    groups, start = [], 0
    while start < len(order):
        limit = int(np.ceil(sizes[order[start]] * (1.0 + slack)))
        stop = int(np.searchsorted(sizes[order], limit, side="right"))
        sel = order[start:stop]
        groups.append(_Group([Xs[j] for j in sel], [rs[j] for j in sel]))
        start = stop
    return Blocks(groups, q, int(sizes.sum()), default_theta(Xs, rs))


def _as_blocks(X_blocks: list | Blocks, r_blocks: list | None) -> Blocks:
    if isinstance(X_blocks, Blocks):
        if r_blocks is not None:
            raise ValueError("pass r_blocks=None together with a Blocks object")
        return X_blocks
    if r_blocks is None:
        raise ValueError("r_blocks is required unless X_blocks is a Blocks object")
    return pack_blocks(X_blocks, r_blocks)


def _tril_inv(L: np.ndarray, out: np.ndarray) -> np.ndarray:
    """Batched inverse of lower-triangular L (B, P, P) by forward substitution, into ``out``.

    ``out`` must be zero above the diagonal. About 2-3x faster than ``np.linalg.inv``
    (general LU) for small P and many blocks.
    """
    dinv = 1.0 / np.diagonal(L, axis1=1, axis2=2)
    out[:, 0, 0] = dinv[:, 0]
    for k in range(1, L.shape[1]):
        row = -(L[:, k : k + 1, :k] @ out[:, :k, : k + 1])[:, 0]
        row[:, k] += 1.0
        out[:, k, : k + 1] = row * dinv[:, k, None]
    return out


def _tril_solve(L: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Batched forward substitution ``L^-1 r`` for L (B, P, P), r (B, P)."""
    beta = np.empty_like(r)
    for k in range(r.shape[1]):
        acc = np.einsum("bj,bj->b", L[:, k, :k], beta[:, :k]) if k else 0.0
        beta[:, k] = (r[:, k] - acc) / L[:, k, k]
    return beta


def _lml_groups(
    theta: np.ndarray, kind: str, groups: list[_Group], n_total: int, eval_gradient: bool
) -> tuple[float, np.ndarray | None]:
    q = theta.shape[0] - 2
    p = np.exp(theta)
    inv_l2, s2, noise = 1.0 / p[:q] ** 2, p[q], p[q + 1]
    value = -0.5 * n_total * _LOG_2PI
    grad = np.zeros(q + 2) if eval_gradient else None
    for g in groups:
        R2, e, Kf, G, Km = g.buf  # R2 is reused as scratch T, and Km as W
        np.multiply(g.D2[0], inv_l2[0], out=R2)  # scaled squared distances
        for k in range(1, q):
            R2 += np.multiply(g.D2[k], inv_l2[k], out=Km)
        if kind == "se":
            np.multiply(R2, -0.5, out=Kf)
            np.exp(Kf, out=Kf)
            Kf *= s2
            if g.padded:
                Kf *= g.pair
            G = Kf  # dKf / dlog l_k = G * D2_k / l_k^2
        else:
            rr = np.sqrt(R2, out=R2)
            rr *= _SQRT5
            np.negative(rr, out=e)
            np.exp(e, out=e)
            e *= s2
            if g.padded:
                e *= g.pair
            np.add(rr, 1.0, out=G)
            G *= e  # s2 (1 + rr) exp(-rr)
            np.multiply(rr, rr, out=Kf)
            Kf *= 1.0 / 3.0
            Kf *= e
            Kf += G  # s2 (1 + rr + rr^2 / 3) exp(-rr)
            G *= 5.0 / 3.0
        np.copyto(Km, Kf)
        diag = np.einsum("bii->bi", Km)  # writable view
        if g.padded:
            diag += noise * g.diag_mask + g.pad_diag
        else:
            diag += noise
        L = np.linalg.cholesky(Km)
        T, W = R2, Km
        value -= np.sum(np.log(np.einsum("bii->bi", L)))
        if not eval_gradient:
            beta = _tril_solve(L, g.r)
            value -= 0.5 * np.sum(beta * beta)
            continue
        Linv = _tril_inv(L, g.Linv)
        beta = np.einsum("bij,bj->bi", Linv, g.r)  # L^-1 r
        value -= 0.5 * np.sum(beta * beta)
        alpha = np.einsum("bji,bj->bi", Linv, beta)  # K^-1 r
        np.matmul(np.swapaxes(Linv, 1, 2), Linv, out=W)  # K^-1
        np.negative(W, out=W)
        W += np.multiply(alpha[:, :, None], alpha[:, None, :], out=T)  # alpha alpha^T - K^-1
        grad[:q] += 0.5 * np.einsum("bij,kbij->k", np.multiply(W, G, out=T), g.D2) * inv_l2
        grad[q] += 0.5 * np.einsum("bij,bij->", W, Kf)
        Wd = np.einsum("bii->bi", W)
        grad[q + 1] += 0.5 * noise * (np.sum(Wd * g.diag_mask) if g.padded else np.sum(Wd))
    return float(value), grad


def log_marginal_likelihood(
    theta: np.ndarray,
    kind: KernelKind,
    X_blocks: list[np.ndarray] | Blocks,
    r_blocks: list[np.ndarray] | None = None,
    eval_gradient: bool = True,
) -> tuple[float, np.ndarray] | float:
    """Log marginal likelihood of independent blocks sharing one zero-mean GP kernel.

    The joint covariance is block-diagonal, so the value is the sum over blocks ``e`` of
    ``-1/2 r_e^T K_e^-1 r_e - 1/2 log|K_e| - n_e/2 log 2 pi`` with
    ``K_e = k(X_e, X_e) + noise_var I``. Blocks of similar size are zero-padded (identity
    on the padding) and stacked so the Cholesky factorisations and solves are batched.

    Parameters
    ----------
    theta : array of shape (q + 2,)
        Log hyperparameters ``[log l_1..l_q, log signal_var, log noise_var]``.
    kind : {"matern52", "se"}
    X_blocks : list of arrays of shape (n_e, q), or Blocks
        Inputs of each block (experience). Empty blocks are ignored. A :class:`Blocks`
        from :func:`pack_blocks` skips validation and packing.
    r_blocks : list of arrays of shape (n_e,), or None (only with a Blocks)
        Residuals ``y - prior_mean`` of each block.
    eval_gradient : bool, default=True
        Also return the gradient with respect to ``theta``.

    Returns
    -------
    value : float
        ``-inf`` if some covariance is not numerically positive definite.
    grad : array of shape (q + 2,)
        Only if ``eval_gradient``; zeros when ``value`` is ``-inf``.
    """
    _check_kind(kind)
    blocks = _as_blocks(X_blocks, r_blocks)
    theta = _check_theta(theta, blocks.q)
    try:
        value, grad = _lml_groups(theta, kind, blocks.groups, blocks.n_total, eval_gradient)
    except np.linalg.LinAlgError:
        value, grad = -np.inf, np.zeros(blocks.q + 2)
    return (value, grad) if eval_gradient else value


def _check_theta(theta: np.ndarray, q: int) -> np.ndarray:
    theta = np.asarray(theta, dtype=float)
    if theta.shape != (q + 2,):
        raise ValueError(f"theta must have shape ({q + 2},) for q={q}; got {theta.shape}")
    if not np.all(np.isfinite(theta)):
        raise ValueError(f"theta must be finite; got {theta}")
    return theta


# -------------------------------------------------------------------- hyperparameter fit


def default_bounds(
    q: int,
    lengthscale: tuple[float, float] = (1e-2, 1e2),
    signal_var: tuple[float, float] = (1e-6, 1e2),
    noise_var: tuple[float, float] = (1e-8, 1e1),
) -> np.ndarray:
    """Log-space box bounds, rows ordered like ``Kernel.theta``.

    Defaults suit inputs scaled to roughly unit range and outputs of O(0.01-1) magnitude.

    Parameters
    ----------
    q : int
        Input dimension (>= 1).
    lengthscale, signal_var, noise_var : tuple of 2 float
        ``(low, high)`` in natural units, positive.

    Returns
    -------
    ndarray of shape (q + 2, 2)
    """
    if int(q) < 1:
        raise ValueError(f"q must be >= 1; got {q}")
    b = np.array([lengthscale] * int(q) + [signal_var, noise_var], dtype=float)
    if np.any(b <= 0) or np.any(b[:, 0] > b[:, 1]):
        raise ValueError(f"bounds must be positive with low <= high; got {b.tolist()}")
    return np.log(b)


def default_theta(X_blocks: list[np.ndarray], r_blocks: list[np.ndarray]) -> np.ndarray:
    """Data-driven starting point of the hyperparameter fit.

    Length scales = per-feature standard deviation of the pooled inputs, signal variance =
    mean squared residual, noise variance = 1 % of that (zero statistics fall back to 1).

    Parameters
    ----------
    X_blocks : list of arrays of shape (n_e, q)
    r_blocks : list of arrays of shape (n_e,)

    Returns
    -------
    ndarray of shape (q + 2,)
        Log-space ``theta``.
    """
    X = np.concatenate([np.asarray(x, dtype=float) for x in X_blocks], axis=0)
    r = np.concatenate([np.asarray(v, dtype=float).reshape(-1) for v in r_blocks])
    ls = X.std(0) if X.shape[0] > 1 else np.ones(X.shape[1])
    ls = np.where(ls > 0, ls, 1.0)
    s2 = float(np.mean(r * r)) if r.size else 1.0
    s2 = s2 if s2 > 0 else 1.0
    return np.log(np.r_[ls, s2, 0.01 * s2])


def fit_kernel(
    kind: KernelKind,
    X_blocks: list[np.ndarray] | Blocks,
    r_blocks: list[np.ndarray] | None = None,
    theta0: np.ndarray | None = None,
    bounds: np.ndarray | None = None,
    n_restarts: int = 2,
    rng: np.random.Generator | int | None = None,
) -> Kernel:
    """Maximum-likelihood kernel for independent blocks (see :func:`log_marginal_likelihood`).

    L-BFGS-B in log space within ``bounds``, started from ``theta0`` (warm start; defaults
    to :func:`default_theta`, clipped into the bounds) and from ``n_restarts`` points drawn
    uniformly in the log-space box. Non-positive-definite covariances count as a large
    penalty. Returns the best local optimum found. BLAS is limited to one thread during
    the fit (via threadpoolctl, if installed): for these small matrices multithreaded
    BLAS only adds overhead, up to 4x on a busy machine.

    Parameters
    ----------
    kind : {"matern52", "se"}
    X_blocks : list of arrays of shape (n_e, q), or Blocks (then ``r_blocks=None``)
    r_blocks : list of arrays of shape (n_e,), or None
    theta0 : array of shape (q + 2,), optional
    bounds : array of shape (q + 2, 2), optional
        Log-space ``[low, high]`` per hyperparameter; default :func:`default_bounds`.
    n_restarts : int, default=2
    rng : numpy Generator, seed or None

    Returns
    -------
    Kernel
    """
    _check_kind(kind)
    blocks = _as_blocks(X_blocks, r_blocks)
    groups, q, n_total = blocks.groups, blocks.q, blocks.n_total
    bounds = default_bounds(q) if bounds is None else np.asarray(bounds, dtype=float)
    if bounds.shape != (q + 2, 2) or np.any(bounds[:, 0] > bounds[:, 1]):
        raise ValueError(f"bounds must have shape ({q + 2}, 2) with low <= high; got {bounds}")
    if theta0 is None:
        theta0 = blocks.theta0
    theta0 = np.clip(_check_theta(theta0, q), bounds[:, 0], bounds[:, 1])
    rng = np.random.default_rng(rng)
    scale = 1.0 / n_total  # keep the objective O(1) for the optimiser's tolerances

    def objective(theta: np.ndarray) -> tuple[float, np.ndarray]:
        try:
            value, grad = _lml_groups(theta, kind, groups, n_total, True)
        except np.linalg.LinAlgError:
            return 1e10, np.zeros(q + 2)
        return -value * scale, -grad * scale

    starts = [theta0] + [rng.uniform(bounds[:, 0], bounds[:, 1]) for _ in range(n_restarts)]
    best_theta, best_f = theta0, np.inf
    limit = threadpool_limits(1, user_api="blas") if threadpool_limits else contextlib.nullcontext()
    with limit:
        for start in starts:
            try:
                res = minimize(objective, start, jac=True, method="L-BFGS-B", bounds=bounds)
            except (ValueError, FloatingPointError):
                continue
            if np.isfinite(res.fun) and res.fun < best_f:
                best_theta, best_f = np.clip(res.x, bounds[:, 0], bounds[:, 1]), res.fun
    return Kernel.from_theta(kind, best_theta)
