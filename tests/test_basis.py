"""SVD basis: rank and subspace recovery on synthetic low-rank data, imputation, held-out error."""

from __future__ import annotations

import numpy as np
import pytest

from clusterte.basis import choose_rank, fit_basis, projection_error


def low_rank(M=20, K=150, r=3, noise=0.01, seed=0):
    rng = np.random.default_rng(seed)
    V = np.linalg.qr(rng.standard_normal((K, r)))[0].T  # (r, K) orthonormal
    intact = rng.standard_normal((K, 3))
    shifts = np.stack(
        [(rng.standard_normal((M, r)) * [5.0, 3.0, 2.0][:r]) @ V for _ in range(3)], axis=2
    )
    outcomes = intact[None] + shifts + noise * rng.standard_normal((M, K, 3))
    return outcomes, intact, V


def principal_angle_cos(A, B):
    return np.linalg.svd(np.linalg.qr(A.T)[0].T @ np.linalg.qr(B.T)[0], compute_uv=False)


def test_recovers_rank_and_subspace():
    outcomes, intact, V = low_rank()
    basis = fit_basis(outcomes, np.ones(outcomes.shape[:2], bool), intact, explained_variance=0.99)
    assert basis.rank == 3
    for d in range(3):
        assert principal_angle_cos(basis.vectors[d], V).min() > 0.999


def test_explicit_rank_and_svd_matches_numpy():
    outcomes, intact, _ = low_rank(noise=0.0)
    basis = fit_basis(outcomes, np.ones(outcomes.shape[:2], bool), intact, rank=2)
    s = np.linalg.svd(outcomes[:, :, 0] - intact[None, :, 0], compute_uv=False)
    np.testing.assert_allclose(basis.singular_values[0], s, atol=1e-9)
    assert basis.vectors.shape == (3, 2, outcomes.shape[1])


def test_invalid_entries_are_imputed_not_averaged():
    outcomes, intact, V = low_rank(noise=0.0)
    valid = np.random.default_rng(1).random(outcomes.shape[:2]) > 0.1
    corrupted = outcomes.copy()
    corrupted[~valid] = 99.0  # a flipped robot's outcome must not leak in
    basis = fit_basis(corrupted, valid, intact, rank=3)
    for d in range(3):
        assert principal_angle_cos(basis.vectors[d], V).min() > 0.99


def test_heldout_error_falls_with_rank():
    outcomes, intact, _ = low_rank(M=25)
    train, held = outcomes[:20], outcomes[20:]
    basis = fit_basis(train, np.ones(train.shape[:2], bool), intact, rank=6)
    err = projection_error(basis, held, np.ones(held.shape[:2], bool))
    assert err[0] == pytest.approx(1.0)
    assert np.all(err[3] < 0.01) and np.all(np.diff(err[:4], axis=0) < 0)


def test_choose_rank():
    s = np.array([[10.0, 1.0, 0.1], [10.0, 5.0, 0.1], [1.0, 1.0, 1.0]])
    assert choose_rank(s[:1], 0.9) == 1
    assert choose_rank(s[:2], 0.99) == 2
    assert choose_rank(s, 0.99) == 3
