"""SVD basis of outcome shifts (seed §3.4, eq. 24).

For each output dimension d, the shifts of the repertoire's outcomes in M simulated conditions
from the intact outcome form A_d (M x K); its first r right singular vectors are basis
functions over policies.

Invalid rollouts (flipped or non-finite) are treated as *missing* entries of A_d, never averaged
in: they are filled by iterative rank-r SVD imputation (start from a zero shift, reconstruct at
rank r, replace only the missing entries, repeat until they change by < 1e-6 or 50 rounds).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = [
    "DIMS",
    "Basis",
    "check_basis",
    "choose_rank",
    "fit_basis",
    "impute_low_rank",
    "projection_error",
]

DIMS = ("dx", "dy", "dyaw")


@dataclass(frozen=True)
class Basis:
    """SVD basis of the outcome shifts.

    Parameters
    ----------
    vectors : array of shape (3, r, K)
        First ``r`` right singular vectors per output dimension (unit norm; sign fixed so
        the largest loading is positive).
    singular_values : array of shape (3, min(M, K))
        All singular values per output dimension.
    intact : array of shape (K, 3)
        The intact outcomes the shifts are taken from.
    rank : int
        ``r``.
    """

    vectors: np.ndarray  # (3, r, K) right singular vectors per output dim
    singular_values: np.ndarray  # (3, min(M, K))
    intact: np.ndarray  # (K, 3)
    rank: int

    @property
    def explained_variance(self) -> np.ndarray:
        """(3, min(M, K)) cumulative fraction of ||A_d||^2 kept by the first i+1 vectors."""
        power = self.singular_values**2
        return np.cumsum(power, axis=1) / np.maximum(power.sum(axis=1, keepdims=True), 1e-300)

    def save_arrays(self) -> dict[str, np.ndarray]:
        """Arrays for ``np.savez`` (read back with :meth:`from_arrays`)."""
        return {
            "vectors": self.vectors,
            "singular_values": self.singular_values,
            "intact": self.intact,
            "rank": np.array(self.rank),
        }

    @classmethod
    def from_arrays(cls, a) -> Basis:
        """Inverse of :meth:`save_arrays` (``a``: a mapping such as an ``np.load`` result)."""
        return cls(a["vectors"], a["singular_values"], a["intact"], int(a["rank"]))


def impute_low_rank(
    A: np.ndarray, missing: np.ndarray, rank: int, rounds: int = 50, tol: float = 1e-6
) -> np.ndarray:
    """Fill missing entries of a matrix by iterated rank-``rank`` reconstruction.

    Parameters
    ----------
    A : array of shape (M, K)
    missing : bool array of shape (M, K)
    rank : int
    rounds : int, default=50
    tol : float, default=1e-6
        Stop once no filled entry changes by more than this.

    Returns
    -------
    ndarray of shape (M, K)
        ``A`` with the missing entries filled (zeros if ``rank`` is 0).
    """
    X = np.where(missing, 0.0, A)
    if not missing.any() or rank == 0:
        return X
    for _ in range(rounds):
        U, S, Vt = np.linalg.svd(X, full_matrices=False)
        R = (U[:, :rank] * S[:rank]) @ Vt[:rank]
        change = np.abs(R[missing] - X[missing]).max()
        X[missing] = R[missing]
        if change < tol:
            break
    return X


def choose_rank(singular_values: np.ndarray, explained_variance: float) -> int:
    """Smallest r whose first r vectors keep ``explained_variance`` of every dim's power.

    Parameters
    ----------
    singular_values : array of shape (3, s)
    explained_variance : float
        Fraction in (0, 1].

    Returns
    -------
    int
    """
    power = singular_values**2
    cum = np.cumsum(power, axis=1) / np.maximum(power.sum(axis=1, keepdims=True), 1e-300)
    return int(
        max(np.searchsorted(cum[d], explained_variance - 1e-12) + 1 for d in range(cum.shape[0]))
    )


def fit_basis(
    outcomes: np.ndarray,
    valid: np.ndarray,
    intact: np.ndarray,
    rank: int | None = None,
    explained_variance: float = 0.9,
) -> Basis:
    """Basis from the outcomes of the simulated conditions (rules in the module docstring).

    Parameters
    ----------
    outcomes : array of shape (M, K, 3)
    valid : bool array of shape (M, K)
        False (or a non-finite outcome) marks a missing entry.
    intact : array of shape (K, 3)
    rank : int, optional
        Default: :func:`choose_rank` with ``explained_variance``; capped at min(M, K).
    explained_variance : float, default=0.9

    Returns
    -------
    Basis
    """
    outcomes, valid, intact = (
        np.asarray(outcomes, float),
        np.asarray(valid, bool),
        np.asarray(intact, float),
    )
    M, K, _ = outcomes.shape
    if valid.shape != (M, K) or intact.shape != (K, 3):
        raise ValueError(
            f"shapes disagree: outcomes {outcomes.shape}, valid {valid.shape}, intact {intact.shape}"
        )
    missing = ~valid | ~np.all(np.isfinite(outcomes), axis=2)
    shifts = outcomes - intact[None]
    # First pass: singular values with zero-filled gaps pick the rank; then impute at that rank.
    svals0 = np.stack(
        [np.linalg.svd(np.where(missing, 0.0, shifts[:, :, d]), compute_uv=False) for d in range(3)]
    )
    r = min(rank if rank is not None else choose_rank(svals0, explained_variance), min(M, K))
    vectors, svals = np.zeros((3, r, K)), np.zeros((3, min(M, K)))
    for d in range(3):
        A = impute_low_rank(shifts[:, :, d], missing, max(r, 1))
        _, S, Vt = np.linalg.svd(A, full_matrices=False)
        # Fix the sign of each vector (largest loading positive) so bases are reproducible.
        signs = np.sign(Vt[np.arange(len(Vt)), np.argmax(np.abs(Vt), axis=1)])
        vectors[d], svals[d] = (Vt * signs[:, None])[:r], S
    return Basis(vectors, svals, intact, r)


def projection_error(
    basis: Basis, outcomes: np.ndarray, valid: np.ndarray, max_rank: int | None = None
) -> np.ndarray:
    """Relative squared error of held-out shifts projected on the first r vectors, r = 0..R.

    Row r, dim d = ||s - P_r s||^2 / ||s||^2 averaged over the held-out conditions (valid
    entries only); row 0 is the intact outcome alone (= 1 by definition).

    Parameters
    ----------
    basis : Basis
    outcomes : array of shape (H, K, 3)
        Held-out conditions' outcomes.
    valid : bool array of shape (H, K)
    max_rank : int, optional
        R; default the basis rank (at most it).

    Returns
    -------
    ndarray of shape (R + 1, 3)
    """
    shifts = np.asarray(outcomes, float) - basis.intact[None]
    R = basis.rank if max_rank is None else max_rank
    if basis.rank < R:
        raise ValueError(f"max_rank {R} exceeds the basis rank {basis.rank}")
    err = np.zeros((R + 1, 3))
    for d in range(3):
        V = basis.vectors[d]
        for m in range(shifts.shape[0]):
            ok = valid[m] & np.isfinite(shifts[m, :, d])
            s = np.where(ok, shifts[m, :, d], 0.0)
            total = float(s @ s)
            for r in range(R + 1):
                Vr = V[:r][:, ok]
                # Least-squares fit on the valid entries only (V restricted to them is not orthonormal).
                coef = np.linalg.lstsq(Vr.T, s[ok], rcond=None)[0] if r else np.zeros(0)
                resid = s[ok] - Vr.T @ coef
                err[r, d] += float(resid @ resid) / max(total, 1e-300) / shifts.shape[0]
    return err


def check_basis(intact: Any, vectors: Any, *, copy: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Validated float arrays (copies with ``copy``) of ``intact`` (K, 3) and ``vectors``
    (3, r, K), r >= 1, both finite; a ValueError says which shape or value is wrong."""
    intact = np.array(intact, dtype=float, copy=copy or None)
    vectors = np.array(vectors, dtype=float, copy=copy or None)
    if intact.ndim != 2 or intact.shape[1] != 3 or intact.shape[0] < 1:
        raise ValueError(
            f"intact must have shape (K, 3) (one (dx, dy, dyaw) row per policy), got {intact.shape}"
        )
    K = intact.shape[0]
    if vectors.ndim != 3 or vectors.shape[0] != 3 or vectors.shape[2] != K:
        raise ValueError(
            f"vectors must have shape (3, r, K) with K = {K} (intact has {K} policies), "
            f"got {vectors.shape}"
        )
    if vectors.shape[1] < 1:
        raise ValueError("vectors must hold at least one basis vector per dim (r >= 1), got r = 0")
    if not np.all(np.isfinite(intact)):
        raise ValueError("intact must be finite (replace missing intact outcomes first)")
    if not np.all(np.isfinite(vectors)):
        raise ValueError("vectors must be finite")
    return intact, vectors
