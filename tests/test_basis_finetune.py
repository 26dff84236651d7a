"""Fine-tuning the SVD basis on fleet experiences: planted shift, no shift, scoring, validation."""

from __future__ import annotations

import json
import math
import zlib

import numpy as np
import pytest

from clusterte.basis_finetune import (
    FinetunedBasis,
    TooFewExperiences,
    finetune_basis,
    reconstruction_error,
)

K, R = 120, 3


def synthetic(
    *,
    shift: float = 0.5,
    n_shifted: int = 60,
    n_experiences: int = 200,
    n_obs: int = 15,
    unobserved: int = 0,
    noise: float = 0.01,
    seed: int = 0,
):
    """Fleet data from V* = V0 + a perturbation of ``shift`` x the column norm on some policies.

    The last ``unobserved`` policies are never observed (and never shifted).
    Returns intact (K, 3), V0 (3, R, K), V* (3, R, K), experiences.
    """
    rng = np.random.default_rng(seed)
    intact = rng.standard_normal((K, 3))
    V0 = np.stack([np.linalg.qr(rng.standard_normal((K, R)))[0].T for _ in range(3)])
    V_true = V0.copy()
    if n_shifted:
        idx = rng.choice(K - unobserved, n_shifted, replace=False)
        pert = rng.standard_normal((3, R, n_shifted))
        pert *= np.linalg.norm(V0[:, :, idx], axis=1, keepdims=True)
        pert *= shift / np.linalg.norm(pert, axis=1, keepdims=True)
        V_true[:, :, idx] += pert
    experiences = []
    for e in range(n_experiences):
        p = rng.choice(K - unobserved, n_obs, replace=False)
        a = rng.standard_normal((3, R))
        c = 0.1 * rng.standard_normal(3)
        y = intact[p] + np.einsum("dr,drn->nd", a, V_true[:, :, p]) + c
        experiences.append((f"robot-{e:04d}", p, y + noise * rng.standard_normal((n_obs, 3))))
    return intact, V0, V_true, experiences


def direct_error(intact, V, experiences, fit_fraction, ridge, seed):
    """reconstruction_error's documented rule, one experience and one dim at a time (lstsq)."""
    sq, count = np.zeros(3), 0
    for eid, p, y in experiences:
        ok = np.all(np.isfinite(y), axis=1)
        p, y = np.asarray(p)[ok], np.asarray(y)[ok]
        n = len(p)
        if n < 2:
            continue
        n_fit = min(max(round(fit_fraction * n), 1), n - 1)
        order = np.random.default_rng([seed, zlib.crc32(eid.encode())]).permutation(n)
        fit, score = np.sort(order[:n_fit]), np.sort(order[n_fit:])
        for d in range(3):
            X = np.column_stack([V[d][:, p].T, np.ones(n)])
            res = y[:, d] - intact[p, d]
            # Ridge on the r weights only: augment with sqrt(ridge) * [I_r, 0].
            aug = np.sqrt(ridge) * np.eye(V.shape[1], V.shape[1] + 1)
            A = np.vstack([X[fit], aug])
            b = np.concatenate([res[fit], np.zeros(V.shape[1])])
            coef = np.linalg.lstsq(A, b, rcond=None)[0]
            sq[d] += np.sum((res[score] - X[score] @ coef) ** 2)
        count += len(score)
    return np.sqrt(sq / count)


@pytest.fixture(scope="module")
def shifted():
    intact, V0, _, experiences = synthetic(seed=1)
    return intact, V0, experiences, finetune_basis(intact, V0, experiences, seed=0)


# ---------------------------------------------------------------------------------------------
# 1. Planted shift
# ---------------------------------------------------------------------------------------------


def test_planted_shift_lowers_heldout_error(shifted):
    _, _, _, res = shifted
    assert isinstance(res, FinetunedBasis)
    assert math.isfinite(res.penalty)
    assert res.heldout_error.mean() < 0.9 * res.heldout_error_svd.mean()
    assert np.all(res.heldout_error < res.heldout_error_svd)
    assert res.changed_policies > 0
    assert res.n_heldout == 50 and res.n_train == 150
    assert len(res.validation) == 5
    best = min(v["relative_error"] for v in res.validation)
    assert best <= 0.99
    chosen = next(v for v in res.validation if v["penalty"] == res.penalty)
    assert chosen["relative_error"] == best
    assert chosen["relative_error"] == pytest.approx(
        np.mean(np.array(chosen["error"]) / res.validation_error_svd)
    )


def test_planted_shift_moves_basis_toward_truth():
    intact, V0, V_true, experiences = synthetic(seed=2)
    res = finetune_basis(intact, V0, experiences, seed=2)
    # The true basis explains the data up to noise; the fine-tuned one is much closer to it.
    err_true = reconstruction_error(intact, V_true, experiences)
    err_svd = reconstruction_error(intact, V0, experiences)
    err_fit = reconstruction_error(intact, res.vectors, experiences)
    assert np.all(err_fit < err_svd)
    assert np.all(err_fit - err_true < 0.5 * (err_svd - err_true))


# ---------------------------------------------------------------------------------------------
# 2. No shift
# ---------------------------------------------------------------------------------------------


# Seeds 0 and 3 keep the SVD; with seed 13 a penalty (10) narrowly wins the inner validation.
@pytest.mark.parametrize("seed", [0, 3, 13])
def test_no_shift_leaves_heldout_error_unchanged(seed):
    intact, V0, _, experiences = synthetic(n_shifted=0, seed=seed)
    res = finetune_basis(intact, V0, experiences, seed=seed)
    rel = np.abs(res.heldout_error - res.heldout_error_svd) / res.heldout_error_svd
    assert np.all(rel < 0.02)
    if math.isinf(res.penalty):
        assert np.array_equal(res.vectors, V0)
        assert res.changed_policies == 0
        assert np.array_equal(res.heldout_error, res.heldout_error_svd)


# ---------------------------------------------------------------------------------------------
# 3. reconstruction_error against a direct formula
# ---------------------------------------------------------------------------------------------


def _tiny():
    rng = np.random.default_rng(7)
    k, r = 5, 1
    intact = rng.standard_normal((k, 3))
    V = rng.standard_normal((3, r, k))
    p = np.array([0, 1, 2, 4])
    y = intact[p] + 0.3 * rng.standard_normal((4, 3))
    return intact, V, ("tiny", p, y)


def test_reconstruction_error_tiny_case_matches_lstsq():
    intact, V, (eid, p, y) = _tiny()
    got = reconstruction_error(intact, V, [(eid, p, y)], fit_fraction=0.5, ridge=1e-12, seed=5)
    # Recompute by hand: 2 fit rows, 2 scored rows, fit a * v + c by plain least squares.
    order = np.random.default_rng([5, zlib.crc32(b"tiny")]).permutation(4)
    fit, score = order[:2], order[2:]
    want = np.zeros(3)
    for d in range(3):
        X = np.column_stack([V[d, 0, p], np.ones(4)])
        res = y[:, d] - intact[p, d]
        coef = np.linalg.lstsq(X[fit], res[fit], rcond=None)[0]
        want[d] = np.sqrt(np.mean((res[score] - X[score] @ coef) ** 2))
    np.testing.assert_allclose(got, want, rtol=1e-6)
    assert got.shape == (3,) and np.all(got > 0)


@pytest.mark.parametrize("ridge", [1e-12, 0.5])
def test_reconstruction_error_pools_rows_and_ridges_weights_only(ridge):
    rng = np.random.default_rng(11)
    k, r = 8, 2
    intact = rng.standard_normal((k, 3))
    V = rng.standard_normal((3, r, k))
    experiences = [
        (f"e{i}", rng.integers(0, k, n), rng.standard_normal((n, 3))) for i, n in enumerate([6, 9])
    ]
    got = reconstruction_error(intact, V, experiences, fit_fraction=0.6, ridge=ridge, seed=2)
    want = direct_error(intact, V, experiences, 0.6, ridge, 2)
    np.testing.assert_allclose(got, want, rtol=1e-8)


def test_reconstruction_error_ignores_nonfinite_rows_and_tiny_experiences():
    intact, V, (eid, p, y) = _tiny()
    base = reconstruction_error(intact, V, [(eid, p, y)])
    p_nan = np.insert(p, 2, 3)
    y_nan = np.insert(y, 2, [np.nan, 0.0, 0.0], axis=0)
    lonely = ("lonely", np.array([1, 2]), np.array([[0.0, 0.0, np.inf], [1.0, 1.0, 1.0]]))
    got = reconstruction_error(intact, V, [(eid, p_nan, y_nan), lonely])
    np.testing.assert_array_equal(got, base)
    with pytest.raises(ValueError, match="no experience can be scored"):
        reconstruction_error(intact, V, [lonely])


# ---------------------------------------------------------------------------------------------
# 4. Unobserved policies, determinism, input validation
# ---------------------------------------------------------------------------------------------


def test_unobserved_policies_keep_svd_columns_exactly():
    intact, V0, _, experiences = synthetic(unobserved=20, seed=4)
    res = finetune_basis(intact, V0, experiences, seed=4)
    assert math.isfinite(res.penalty)
    np.testing.assert_array_equal(res.vectors[:, :, K - 20 :], V0[:, :, K - 20 :])
    observed = np.unique(np.concatenate([p for _, p, _ in experiences]))
    assert res.changed_policies == len(observed) == K - 20
    assert np.all(np.any(res.vectors[:, :, observed] != V0[:, :, observed], axis=(0, 1)))


def test_deterministic_given_seed(shifted):
    intact, V0, experiences, res = shifted
    again = finetune_basis(intact, V0, experiences, seed=0)
    np.testing.assert_array_equal(again.vectors, res.vectors)
    assert again.to_json() == res.to_json()
    # The splits depend on the ids, not on the order the experiences arrive in.
    shuffled = finetune_basis(intact, V0, experiences[::-1], seed=0)
    assert shuffled.penalty == res.penalty
    np.testing.assert_allclose(shuffled.vectors, res.vectors, rtol=0, atol=1e-10)
    np.testing.assert_allclose(shuffled.heldout_error, res.heldout_error, rtol=1e-10)


def test_input_validation():
    intact, V0, _, experiences = synthetic(n_experiences=6, seed=5)
    exps = experiences[:5]
    with pytest.raises(ValueError, match=r"intact must have shape \(K, 3\)"):
        finetune_basis(intact[:, :2], V0, exps)
    with pytest.raises(ValueError, match=r"vectors must have shape \(3, r, K\)"):
        finetune_basis(intact, V0[:, :, :-1], exps)
    with pytest.raises(ValueError, match=r"vectors must have shape \(3, r, K\)"):
        reconstruction_error(intact, V0[:2], exps)
    for bad_id in (K, -1):
        p = exps[0][1].copy()
        p[3] = bad_id
        with pytest.raises(ValueError, match=r"policy ids must be in \[0, 120\)"):
            finetune_basis(intact, V0, [(exps[0][0], p, exps[0][2]), *exps[1:]])
    with pytest.raises(ValueError, match=r"outcomes must have shape \(n, 3\)"):
        reconstruction_error(intact, V0, [(exps[0][0], exps[0][1], exps[0][2][:, :2])])
    with pytest.raises(ValueError, match="occurs twice"):
        finetune_basis(intact, V0, [*exps, exps[0]])
    with pytest.raises(TooFewExperiences, match="at least 4 experiences.*got 3"):
        finetune_basis(intact, V0, exps[:3])  # a ValueError the re-clustering can tell apart
    # Experiences without 2 finite rows do not count toward the 4 needed.
    nan_rows = np.full_like(exps[3][2], np.nan)
    with pytest.raises(ValueError, match="at least 4 experiences.*got 3"):
        finetune_basis(intact, V0, [*exps[:3], (exps[3][0], exps[3][1], nan_rows)])
    with pytest.raises(ValueError, match="penalties"):
        finetune_basis(intact, V0, exps, penalties=(0.0, 1.0))
    # Four usable experiences are enough.
    res = finetune_basis(intact, V0, exps[:4])
    assert res.n_heldout == 1 and res.n_train == 3


# ---------------------------------------------------------------------------------------------
# 5. JSON summary
# ---------------------------------------------------------------------------------------------


def test_to_json_is_strict_json(shifted):
    _, _, _, res = shifted
    summary = json.loads(json.dumps(res.to_json(), allow_nan=False))
    assert summary["penalty"] == res.penalty and summary["svd_kept"] is False
    assert len(summary["validation"]) == 5 and "vectors" not in summary
    intact, V0, _, experiences = synthetic(n_shifted=0, seed=0)
    kept = finetune_basis(intact, V0, experiences, penalties=(1e6,))
    summary = json.loads(json.dumps(kept.to_json(), allow_nan=False))
    assert summary["svd_kept"] is True and summary["penalty"] is None


def test_seed_keys_make_the_result_independent_of_experience_ids():
    """Regression (#21): splits were seeded by experience id, which carries a code hash."""
    intact, V0, _, exps = synthetic(n_experiences=24, seed=5)
    keys = {eid: 1000 + k for k, (eid, _, _) in enumerate(exps)}
    renamed = [(f"{eid}-epOTHER", p, y) for eid, p, y in exps]
    renamed_keys = {f"{eid}-epOTHER": k for eid, k in keys.items()}
    a = finetune_basis(intact, V0, exps, iterations=3, seed_keys=keys)
    b = finetune_basis(intact, V0, renamed, iterations=3, seed_keys=renamed_keys)
    np.testing.assert_array_equal(a.vectors, b.vectors)
    assert a.to_json() == b.to_json()
    # Without keys the ids seed the splits: the same data under other ids is split otherwise.
    c = finetune_basis(intact, V0, renamed, iterations=3)
    assert c.to_json() != a.to_json()
    with pytest.raises(ValueError, match="no key for experience"):
        finetune_basis(intact, V0, exps, iterations=3, seed_keys={})
