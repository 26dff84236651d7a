"""Fine-tuning of the SVD outcome-shift basis on the fleet's observed outcomes.

The SVD basis (:mod:`clusterte.basis`) minimises the error on *simulated* outcomes; the outcomes
the deployed robots report are shifted from those. This module adapts the basis to the fleet
and checks on held-out experiences that the adapted basis represents real outcomes better.

Model, per output dimension d independently: an observation of policy p in experience e has
the residual ``y - intact[p, d]``, modelled as ``vectors[d][:, p] @ a_e + c_e`` with
per-experience coefficients ``a_e`` (r,) and offset ``c_e``.

Fine-tuning is alternating least squares started from the SVD basis V0:

(a) fit every experience's ``(a_e, c_e)`` by ridge least squares given V (ridge ``ridge`` on
    ``a_e`` only, never on the offset);
(b) for every policy k observed at least once, set its column to the closed-form minimiser of
    ``sum over its observations (res - v_k @ a_e - c_e)^2 + lam * ||v_k - V0[:, k]||^2``.
    Policies never observed keep their V0 column exactly.

The penalty is scale-free: ``lam = penalty * mean_e ||a_e||^2``, the mean taken over the
experiences being fitted with their coefficients fitted on V0. One observation with typical
coefficients contributes about ``a_e a_e^T`` (trace ``||a_e||^2``) to the normal equations of a
column, so ``penalty`` is measured in *observations' worth* of pull toward the SVD column: with
``penalty=3`` a policy needs several more than 3 observations before the fleet data dominate.

Observations (rows) with any non-finite outcome are ignored. Experiences left with fewer than
two finite rows are ignored too: they cannot be scored, and with a free offset a single
observation carries no information about the basis.

Unlike the penalty, ``ridge`` is absolute (units of ``a_e``): with unit-norm basis rows over K
policies the columns are ~1/sqrt(K) small, so ``ridge`` shrinks ``a_e`` noticeably when K is
large and experiences are short, and fine-tuning can then gain partly by inflating the observed
columns to undo that shrinkage rather than by following a genuine shift.

The held-out reconstruction error (:func:`reconstruction_error`) splits each experience's finite
rows into a fit part and a scored part with a generator seeded by ``(seed, key)``, the key being
the experience's seed key (``seed_keys``, e.g. from its robot) or ``crc32(id)``, so two bases
are always scored on identical splits.
"""

from __future__ import annotations

import math
import numbers
import zlib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import sparse

from clusterte.basis import check_basis

__all__ = ["FinetunedBasis", "TooFewExperiences", "finetune_basis", "reconstruction_error"]


class TooFewExperiences(ValueError):
    """Fewer usable experiences than a held-out, an inner-fit and an inner-validation set need."""


#: Fraction of each experience's rows fitted (rest scored) when ``finetune_basis`` validates.
_SCORE_FIT_FRACTION = 0.5
#: Fraction of the training experiences used for the inner validation of the penalty.
_INNER_VALIDATION_FRACTION = 0.25
#: A penalty is only chosen if it beats the SVD's mean inner-validation error by this (relative).
_MIN_RELATIVE_GAIN = 0.01


# --------------------------------------------------------------------------------------------
# Input handling
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class _Pool:
    """Finite observations of the usable experiences, concatenated (rows grouped by experience).

    Attributes
    ----------
    ids : tuple of str, length E
    exp : int array of shape (N,)
        Experience index of each row, non-decreasing; every experience has >= 2 rows.
    policy : int array of shape (N,)
    outcome : float array of shape (N, 3)
        All finite.
    fit : bool array of shape (N,)
        Row belongs to the fit part of the experience's scoring split (every experience has at
        least one fit and one scored row).
    keys : tuple of int, length E
        Each experience's seed key (its split and its place in the shuffles).
    """

    ids: tuple[str, ...]
    exp: np.ndarray
    policy: np.ndarray
    outcome: np.ndarray
    fit: np.ndarray
    keys: tuple[int, ...] = ()

    @property
    def n_experiences(self) -> int:
        return len(self.ids)

    def subset(self, index: np.ndarray) -> _Pool:
        """The pool restricted to experiences ``index`` (renumbered in ascending order)."""
        index = np.sort(np.asarray(index, dtype=np.intp))
        remap = np.full(self.n_experiences, -1, dtype=np.intp)
        remap[index] = np.arange(len(index))
        rows = remap[self.exp] >= 0
        return _Pool(
            ids=tuple(self.ids[i] for i in index),
            exp=remap[self.exp[rows]],
            policy=self.policy[rows],
            outcome=self.outcome[rows],
            fit=self.fit[rows],
            keys=tuple(self.keys[i] for i in index) if self.keys else (),
        )


def _check_seed(seed: Any) -> int:
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    return int(seed)


def _check_fraction(name: str, value: Any) -> float:
    value = float(value)
    if not 0.0 < value < 1.0:
        raise ValueError(f"{name} must be in (0, 1), got {value}")
    return value


def _check_ridge(ridge: Any) -> float:
    ridge = float(ridge)
    if not (math.isfinite(ridge) and ridge >= 0.0):
        raise ValueError(f"ridge must be finite and >= 0, got {ridge}")
    return ridge


def _seed_key(experience_id: str, seed_keys: Mapping[str, int] | None) -> int:
    """The experience's integer seed key: ``seed_keys[id]``, or ``crc32(id)`` without keys."""
    if seed_keys is None:
        return zlib.crc32(experience_id.encode())
    try:
        return int(seed_keys[experience_id])
    except KeyError:
        raise ValueError(f"seed_keys has no key for experience {experience_id!r}") from None


def _split_rows(key: int, n: int, fit_fraction: float, seed: int) -> np.ndarray:
    """(n,) bool fit mask: the first ``n_fit`` entries of a permutation seeded by the key."""
    n_fit = min(max(round(fit_fraction * n), 1), n - 1)
    order = np.random.default_rng([seed, key]).permutation(n)
    fit = np.zeros(n, dtype=bool)
    fit[order[:n_fit]] = True
    return fit


def _build_pool(
    experiences: Iterable[tuple[str, Any, Any]],
    K: int,
    fit_fraction: float,
    seed: int,
    seed_keys: Mapping[str, int] | None = None,
) -> _Pool:
    """Validate the experiences and keep their finite rows (see :class:`_Pool`)."""
    ids: list[str] = []
    policies: list[np.ndarray] = []
    outcomes: list[np.ndarray] = []
    fits: list[np.ndarray] = []
    keys: list[int] = []
    seen: set[str] = set()
    for i, item in enumerate(experiences):
        try:
            experience_id, policy_ids, outcome = item
        except (TypeError, ValueError):
            raise ValueError(
                f"experience #{i} must be a tuple (experience_id, policy_ids, outcomes)"
            ) from None
        if not isinstance(experience_id, str):
            raise ValueError(
                f"experience #{i}: experience_id must be a str, got {type(experience_id).__name__}"
            )
        if experience_id in seen:
            raise ValueError(
                f"experience id {experience_id!r} occurs twice; ids must be unique "
                "(merge or rename the duplicates)"
            )
        seen.add(experience_id)
        p = np.asarray(policy_ids)
        y = np.asarray(outcome, dtype=float)
        if p.ndim != 1:
            raise ValueError(
                f"experience {experience_id!r}: policy_ids must be 1-D (n,), got shape {p.shape}"
            )
        if p.size and not np.issubdtype(p.dtype, np.integer):
            raise ValueError(
                f"experience {experience_id!r}: policy_ids must be integers, got dtype {p.dtype}"
            )
        if y.ndim != 2 or y.shape != (len(p), 3):
            raise ValueError(
                f"experience {experience_id!r}: outcomes must have shape (n, 3) = ({len(p)}, 3) "
                f"to match its {len(p)} policy ids, got {y.shape}"
            )
        if p.size and (p.min() < 0 or p.max() >= K):
            bad = p[(p < 0) | (p >= K)]
            raise ValueError(
                f"experience {experience_id!r}: policy ids must be in [0, {K}) "
                f"(the repertoire has K = {K} policies), got {bad[:5].tolist()}"
            )
        finite = np.all(np.isfinite(y), axis=1)
        n = int(finite.sum())
        if n < 2:
            continue
        ids.append(experience_id)
        policies.append(p[finite].astype(np.intp))
        outcomes.append(y[finite])
        keys.append(_seed_key(experience_id, seed_keys))
        fits.append(_split_rows(keys[-1], n, fit_fraction, seed))
    if not ids:
        empty = np.zeros(0, dtype=np.intp)
        return _Pool((), empty, empty, np.zeros((0, 3)), np.zeros(0, dtype=bool), ())
    return _Pool(
        ids=tuple(ids),
        keys=tuple(keys),
        exp=np.repeat(np.arange(len(ids)), [len(p) for p in policies]),
        policy=np.concatenate(policies),
        outcome=np.concatenate(outcomes),
        fit=np.concatenate(fits),
    )


# --------------------------------------------------------------------------------------------
# Numerics. Internal layout is feature-major: the basis as (r, K, 3), designs as (m, N, 3),
# coefficients as (r + 1, E, 3) -- products and sums then run over contiguous (N, 3) blocks.
# --------------------------------------------------------------------------------------------


def _indicator(groups: np.ndarray, n_groups: int) -> sparse.csr_array:
    """(G, N) 0/1 matrix whose row g sums the observations of group g."""
    n = len(groups)
    return sparse.csr_array((np.ones(n), (groups, np.arange(n))), shape=(n_groups, n))


def _grouped_normal_equations(
    X: np.ndarray, target: np.ndarray, S: sparse.csr_array
) -> tuple[np.ndarray, np.ndarray]:
    """Per-group sums of ``x x^T`` and ``x t`` for every dim.

    Parameters
    ----------
    X : array of shape (m, N, 3)
        Design rows, feature-major.
    target : array of shape (N, 3)
    S : sparse array of shape (G, N)
        Group indicator (:func:`_indicator`).

    Returns
    -------
    gram : ndarray of shape (3, G, m, m)
    rhs : ndarray of shape (3, G, m)
    """
    m = X.shape[0]
    iu, ju = np.triu_indices(m)
    n_tri = len(iu)
    feats = np.empty((n_tri + m, *X.shape[1:]))
    start = 0
    for i in range(m):  # upper triangle of x x^T, row i: x_i * x_i..m
        np.multiply(X[i : i + 1], X[i:], out=feats[start : start + m - i])
        start += m - i
    np.multiply(X, target, out=feats[n_tri:])
    sums = np.stack([S @ f for f in feats]).transpose(2, 1, 0)  # (3, G, n_tri + m)
    gram = np.empty((3, S.shape[0], m, m))
    gram[..., iu, ju] = sums[..., :n_tri]
    gram[..., ju, iu] = sums[..., :n_tri]
    return gram, sums[..., n_tri:]


def _solve(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Batched ``A x = b`` for A (..., m, m), b (..., m); pseudo-inverse if some A is singular."""
    try:
        return np.linalg.solve(A, b[..., None])[..., 0]
    except np.linalg.LinAlgError:
        return (np.linalg.pinv(A) @ b[..., None])[..., 0]


def _fit_coefficients(
    Vf: np.ndarray, res: np.ndarray, policy: np.ndarray, S: sparse.csr_array, ridge: float
) -> np.ndarray:
    """Ridge fit of every experience's coefficients and offset, all dims at once.

    Parameters
    ----------
    Vf : array of shape (r, K, 3)
        The basis, feature-major.
    res : array of shape (N, 3)
        Residuals from the intact outcomes.
    policy : int array of shape (N,)
    S : sparse array of shape (E, N)
        Experience indicator of the rows.
    ridge : float
        Penalty on the r coefficients (not the offset).

    Returns
    -------
    ndarray of shape (r + 1, E, 3)
        ``[:r]`` the coefficients ``a_e``, ``[r]`` the offset ``c_e``.
    """
    r = Vf.shape[0]
    X = np.empty((r + 1, len(policy), 3))
    X[:r] = Vf[:, policy]
    X[r] = 1.0
    gram, rhs = _grouped_normal_equations(X, res, S)
    diag = np.arange(r)
    gram[..., diag, diag] += ridge
    return _solve(gram, rhs).transpose(2, 1, 0)


def _update_columns(
    V0f: np.ndarray,
    theta: np.ndarray,
    res: np.ndarray,
    exp: np.ndarray,
    S: sparse.csr_array,
    observed: np.ndarray,
    lam: np.ndarray,
) -> np.ndarray:
    """Closed-form column update (step (b) of the module docstring), all dims at once.

    Parameters
    ----------
    V0f : array of shape (r, K, 3)
        SVD basis, feature-major.
    theta : array of shape (r + 1, E, 3)
        Current coefficients and offsets.
    res : array of shape (N, 3)
    exp : int array of shape (N,)
    S : sparse array of shape (K_obs, N)
        Indicator of the rows' policies among ``observed``.
    observed : int array of shape (K_obs,)
    lam : array of shape (3,)

    Returns
    -------
    ndarray of shape (r, K, 3)
        Unobserved policies keep their V0 column exactly.
    """
    r = V0f.shape[0]
    th = theta[:, exp]  # (r + 1, N, 3)
    gram, rhs = _grouped_normal_equations(th[:r], res - th[r], S)
    diag = np.arange(r)
    gram[..., diag, diag] += lam[:, None, None]
    rhs += lam[:, None, None] * V0f[:, observed].transpose(2, 1, 0)
    Vf = V0f.copy()
    Vf[:, observed] = _solve(gram, rhs).transpose(2, 1, 0)
    return Vf


def _finetune(
    intact: np.ndarray,
    V0: np.ndarray,
    pool: _Pool,
    penalty: float,
    iterations: int,
    ridge: float,
) -> np.ndarray:
    """ALS fine-tuning of ``V0`` (3, r, K) on ``pool`` (module docstring); returns (3, r, K)."""
    r = V0.shape[1]
    V0f = np.ascontiguousarray(V0.transpose(1, 2, 0))
    res = pool.outcome - intact[pool.policy]
    S_exp = _indicator(pool.exp, pool.n_experiences)
    observed, which = np.unique(pool.policy, return_inverse=True)
    S_pol = _indicator(which, len(observed))
    theta = _fit_coefficients(V0f, res, pool.policy, S_exp, ridge)
    # Scale-free penalty: ``penalty`` observations' worth of typical coefficients.
    scale = np.mean(np.sum(theta[:r] ** 2, axis=0), axis=0)  # (3,)
    lam = penalty * np.maximum(scale, 1e-12)
    Vf = V0f
    for it in range(iterations):
        if it:
            theta = _fit_coefficients(Vf, res, pool.policy, S_exp, ridge)
        Vf = _update_columns(V0f, theta, res, pool.exp, S_pol, observed, lam)
    return np.ascontiguousarray(Vf.transpose(2, 0, 1))


def _pool_error(intact: np.ndarray, V: np.ndarray, pool: _Pool, ridge: float) -> np.ndarray:
    """(3,) RMS error on the scored rows after fitting on the fit rows (per experience)."""
    r = V.shape[1]
    Vf = np.ascontiguousarray(V.transpose(1, 2, 0))
    res = pool.outcome - intact[pool.policy]
    fit, score = pool.fit, ~pool.fit
    S = _indicator(pool.exp[fit], pool.n_experiences)
    theta = _fit_coefficients(Vf, res[fit], pool.policy[fit], S, ridge)
    th = theta[:, pool.exp[score]]  # (r + 1, N_score, 3)
    pred = np.einsum("rnd,rnd->nd", Vf[:, pool.policy[score]], th[:r]) + th[r]
    return np.sqrt(np.mean((res[score] - pred) ** 2, axis=0))


# --------------------------------------------------------------------------------------------
# Public API
# --------------------------------------------------------------------------------------------


def reconstruction_error(
    intact: np.ndarray,
    vectors: np.ndarray,
    experiences: Iterable[tuple[str, np.ndarray, np.ndarray]],
    *,
    fit_fraction: float = 0.5,
    ridge: float = 1e-3,
    seed: int = 0,
    seed_keys: Mapping[str, int] | None = None,
) -> np.ndarray:
    """Held-out reconstruction error of a basis on the fleet's experiences.

    For every experience, its n finite rows are split into a fit part of
    ``n_fit = clip(round(fit_fraction * n), 1, n - 1)`` rows (Python's ``round``) and a scored part: the fit rows are
    ``np.random.default_rng([seed, zlib.crc32(id.encode())]).permutation(n)[:n_fit]`` (indices
    into the finite rows, in their original order). Per dim, the r coefficients and the offset
    are fitted on the fit part by ridge least squares (penalty ``ridge`` on the coefficients,
    none on the offset) and the scored part is predicted. Experiences with fewer than two
    finite rows are skipped.

    Parameters
    ----------
    intact : array of shape (K, 3)
        Intact outcomes of every policy.
    vectors : array of shape (3, r, K)
        Basis per output dim.
    experiences : iterable of (str, int array (n,), float array (n, 3))
        ``(experience_id, policy_ids, outcomes)``; ids unique; rows with a non-finite outcome
        are ignored.
    fit_fraction : float, default=0.5
        In (0, 1).
    ridge : float, default=1e-3
        >= 0.
    seed : int, default=0
        Non-negative.
    seed_keys : mapping of str to int, optional
        Seed key per experience, in place of ``crc32(id)`` (see :func:`finetune_basis`).

    Returns
    -------
    ndarray of shape (3,)
        RMS error per dim over all scored rows of all experiences.

    Raises
    ------
    ValueError
        On malformed inputs, or if no experience has at least two finite rows.
    """
    intact, vectors = check_basis(intact, vectors, copy=True)
    fit_fraction = _check_fraction("fit_fraction", fit_fraction)
    ridge = _check_ridge(ridge)
    seed = _check_seed(seed)
    pool = _build_pool(experiences, intact.shape[0], fit_fraction, seed, seed_keys)
    if pool.n_experiences == 0:
        raise ValueError(
            "no experience can be scored: each needs at least 2 observations with finite outcomes"
        )
    return _pool_error(intact, vectors, pool, ridge)


@dataclass(frozen=True, eq=False)
class FinetunedBasis:
    """Result of :func:`finetune_basis`.

    Parameters
    ----------
    vectors : array of shape (3, r, K)
        The fine-tuned basis, refitted on all experiences with the chosen penalty; equal to the
        input vectors if the SVD basis was kept.
    penalty : float
        Chosen penalty (in observations' worth, see the module docstring); ``math.inf`` means
        the SVD basis was kept.
    heldout_error_svd : array of shape (3,)
        :func:`reconstruction_error` of the SVD basis on the held-out experiences.
    heldout_error : array of shape (3,)
        Same for the basis fine-tuned on the training experiences only, with the chosen
        penalty (equal to ``heldout_error_svd`` when the SVD basis was kept).
    validation : tuple of dict
        One record per candidate penalty, in the given order:
        ``{"penalty": float, "error": [3 floats], "mean_error": float, "relative_error":
        float}`` on the inner
        validation experiences.
    n_train : int
        Training experiences (inner fit + inner validation).
    n_heldout : int
        Held-out experiences.
    changed_policies : int
        Policies whose column of ``vectors`` differs from the SVD basis in some dim (the
        policies observed in the fleet, unless the SVD basis was kept).
    validation_error_svd : array of shape (3,)
        The SVD basis's error on the inner validation experiences (the bar the penalties had
        to beat by 1 % in relative error).
    """

    vectors: np.ndarray
    penalty: float
    heldout_error_svd: np.ndarray
    heldout_error: np.ndarray
    validation: tuple[dict, ...]
    n_train: int
    n_heldout: int
    changed_policies: int
    validation_error_svd: np.ndarray | None = None

    @property
    def svd_kept(self) -> bool:
        """True if no penalty beat the SVD basis and it was returned unchanged."""
        return math.isinf(self.penalty)

    def to_json(self) -> dict:
        """JSON-able summary (strict JSON: the kept-SVD penalty is ``None``; no vectors).

        Returns
        -------
        dict
        """
        svd_mean = float(np.mean(self.heldout_error_svd))
        mean = float(np.mean(self.heldout_error))
        return {
            "penalty": None if self.svd_kept else float(self.penalty),
            "svd_kept": self.svd_kept,
            "rank": int(self.vectors.shape[1]),
            "n_policies": int(self.vectors.shape[2]),
            "heldout_error_svd": [float(x) for x in self.heldout_error_svd],
            "heldout_error": [float(x) for x in self.heldout_error],
            "heldout_mean_error_svd": svd_mean,
            "heldout_mean_error": mean,
            "heldout_relative_gain": (svd_mean - mean) / svd_mean if svd_mean > 0 else 0.0,
            "validation_error_svd": (
                None
                if self.validation_error_svd is None
                else [float(x) for x in self.validation_error_svd]
            ),
            "validation": [
                {
                    "penalty": float(v["penalty"]),
                    "error": [float(x) for x in v["error"]],
                    "mean_error": float(v["mean_error"]),
                    "relative_error": float(v["relative_error"]),
                }
                for v in self.validation
            ],
            "n_train": int(self.n_train),
            "n_heldout": int(self.n_heldout),
            "changed_policies": int(self.changed_policies),
        }


def _check_finetune_options(
    holdout_fraction: Any, ridge: Any, seed: Any, iterations: Any, penalties: Sequence[float]
) -> tuple[float, float, int, list[float]]:
    """Checked ``(holdout_fraction, ridge, seed, penalties)`` of :func:`finetune_basis`."""
    holdout_fraction = _check_fraction("holdout_fraction", holdout_fraction)
    ridge = _check_ridge(ridge)
    seed = _check_seed(seed)
    if isinstance(iterations, bool) or not isinstance(iterations, numbers.Integral):
        raise ValueError(f"iterations must be an integer, got {iterations!r}")
    if iterations < 0:
        raise ValueError(f"iterations must be >= 0, got {iterations}")
    penalty_list = [float(p) for p in penalties]
    if not penalty_list or not all(math.isfinite(p) and p > 0 for p in penalty_list):
        raise ValueError(
            f"penalties must be a non-empty list of finite values > 0, got {penalties}"
        )
    return holdout_fraction, ridge, seed, penalty_list


def _split_experiences(
    pool: _Pool, holdout_fraction: float, seed: int, seed_keys: Mapping[str, int] | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Shuffled ``(held-out, training, inner validation, inner fit)`` experience indices."""
    E = pool.n_experiences
    if E < 4:
        raise TooFewExperiences(
            f"finetune_basis needs at least 4 experiences with >= 2 finite observations each "
            f"(held-out, inner fit and inner validation sets), got {E}"
        )
    if seed_keys is None:
        ordered = sorted(range(E), key=pool.ids.__getitem__)
    else:
        ordered = sorted(range(E), key=lambda i: (pool.keys[i], pool.ids[i]))
    shuffled = np.array(ordered, dtype=np.intp)[np.random.default_rng(seed).permutation(E)]
    n_heldout = min(max(round(holdout_fraction * E), 1), E - 2)
    held_idx, train_idx = shuffled[:n_heldout], shuffled[n_heldout:]
    n_val = min(max(round(_INNER_VALIDATION_FRACTION * len(train_idx)), 1), len(train_idx) - 1)
    val_idx, inner_idx = train_idx[:n_val], train_idx[n_val:]
    return held_idx, train_idx, val_idx, inner_idx


def _validate_penalties(
    intact: np.ndarray,
    V0: np.ndarray,
    inner: _Pool,
    val: _Pool,
    penalty_list: list[float],
    iterations: int,
    ridge: float,
) -> tuple[np.ndarray, list[dict]]:
    """The SVD's inner-validation error and one record per penalty fine-tuned on ``inner``."""
    val_error_svd = _pool_error(intact, V0, val, ridge)
    records = []
    for penalty in penalty_list:
        err = _pool_error(
            intact, _finetune(intact, V0, inner, penalty, iterations, ridge), val, ridge
        )
        records.append(
            {
                "penalty": penalty,
                "error": err.tolist(),
                "mean_error": float(err.mean()),
                # scale-free: dyaw (rad) must not outvote dx and dy (m)
                "relative_error": float(np.mean(err / np.maximum(val_error_svd, 1e-300))),
            }
        )
    return val_error_svd, records


def _heldout_and_final(
    intact: np.ndarray,
    V0: np.ndarray,
    pools: tuple[_Pool, _Pool, _Pool],
    penalty: float | None,
    iterations: int,
    ridge: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(held-out error of the SVD, held-out error, final vectors)``; ``penalty`` None keeps V0.

    ``pools`` are the (all, training, held-out) experiences.
    """
    pool, train, held = pools
    heldout_error_svd = _pool_error(intact, V0, held, ridge)
    if penalty is None:
        return heldout_error_svd, heldout_error_svd.copy(), V0
    V_train = _finetune(intact, V0, train, penalty, iterations, ridge)
    heldout_error = _pool_error(intact, V_train, held, ridge)
    final = _finetune(intact, V0, pool, penalty, iterations, ridge)
    return heldout_error_svd, heldout_error, final


def finetune_basis(
    intact: np.ndarray,
    vectors: np.ndarray,
    experiences: Iterable[tuple[str, np.ndarray, np.ndarray]],
    *,
    penalties: Sequence[float] = (0.3, 1.0, 3.0, 10.0, 30.0),
    holdout_fraction: float = 0.25,
    iterations: int = 10,
    ridge: float = 1e-3,
    seed: int = 0,
    seed_keys: Mapping[str, int] | None = None,
) -> FinetunedBasis:
    """Fine-tune the SVD basis on the fleet's experiences, choosing the penalty by validation.

    The usable experiences (>= 2 finite rows), sorted by seed key (by id without
    ``seed_keys``) and shuffled with ``seed``, are
    split into held-out (``holdout_fraction``, at least 1) and training experiences; the
    training ones again into inner fit (75 %) and inner validation (25 %, at least 1). Every
    penalty is fine-tuned on the inner fit and scored (:func:`reconstruction_error` with
    ``fit_fraction=0.5``) on the inner validation, as is the SVD basis. The penalty with the
    lowest relative error (the mean over dimensions of its error over the SVD's, so that no
    unit outvotes another) is chosen if that is below 0.99; otherwise the SVD basis is kept. The held-out error is that of the basis fine-tuned on all training
    experiences; the returned vectors are fine-tuned on all usable experiences. Method and
    penalty scale: see the module docstring.

    Parameters
    ----------
    intact : array of shape (K, 3)
        Intact (simulated) outcomes of every policy.
    vectors : array of shape (3, r, K)
        SVD basis V0 per output dim.
    experiences : iterable of (str, int array (n,), float array (n, 3))
        ``(experience_id, policy_ids, outcomes)``; ids unique, policy ids in [0, K); rows with a
        non-finite outcome are ignored.
    penalties : sequence of float, default=(0.3, 1.0, 3.0, 10.0, 30.0)
        Candidate penalties, finite and > 0, in observations' worth of pull toward V0.
    holdout_fraction : float, default=0.25
        In (0, 1).
    iterations : int, default=10
        ALS rounds (>= 0; 0 returns V0 for every penalty).
    ridge : float, default=1e-3
        Ridge on the per-experience coefficients (not the offset), >= 0.
    seed : int, default=0
        Non-negative; the result is a deterministic function of the inputs and ``seed``.
    seed_keys : mapping of str to int, optional
        Each experience's seed key (``clusterte.seeding.experience_key``): its scoring split and
        its place in the held-out shuffle are drawn from it instead of from its id, so
        renaming experiences changes nothing. Must cover every usable experience.

    Returns
    -------
    FinetunedBasis

    Raises
    ------
    ValueError
        On malformed inputs, or fewer than 4 usable experiences.
    """
    intact, V0 = check_basis(intact, vectors, copy=True)
    holdout_fraction, ridge, seed, penalty_list = _check_finetune_options(
        holdout_fraction, ridge, seed, iterations, penalties
    )
    pool = _build_pool(experiences, intact.shape[0], _SCORE_FIT_FRACTION, seed, seed_keys)
    held_idx, train_idx, val_idx, inner_idx = _split_experiences(
        pool, holdout_fraction, seed, seed_keys
    )
    held, train = pool.subset(held_idx), pool.subset(train_idx)
    val, inner = pool.subset(val_idx), pool.subset(inner_idx)

    val_error_svd, records = _validate_penalties(
        intact, V0, inner, val, penalty_list, iterations, ridge
    )
    best = int(np.argmin([rec["relative_error"] for rec in records]))
    keep_svd = records[best]["relative_error"] > 1.0 - _MIN_RELATIVE_GAIN
    chosen = math.inf if keep_svd else penalty_list[best]
    heldout_error_svd, heldout_error, final = _heldout_and_final(
        intact, V0, (pool, train, held), None if keep_svd else chosen, iterations, ridge
    )
    return FinetunedBasis(
        vectors=final,
        penalty=chosen,
        heldout_error_svd=heldout_error_svd,
        heldout_error=heldout_error,
        validation=tuple(records),
        n_train=len(train_idx),
        n_heldout=len(held_idx),
        changed_policies=int(np.any(final != V0, axis=(0, 1)).sum()),
        validation_error_svd=val_error_svd,
    )
