"""Tests for clusterte.gp against scikit-learn and direct dense computations."""

import numpy as np
import pytest
from scipy.linalg import cho_factor, cho_solve
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF, ConstantKernel, Matern, WhiteKernel

from clusterte.gp import (
    GaussianProcess,
    Kernel,
    default_bounds,
    fit_kernel,
    kernel_matrix,
    log_marginal_likelihood,
    pack_blocks,
)

KINDS = ["matern52", "se"]


def sk_kernel(k: Kernel):
    base = (
        Matern(length_scale=k.lengthscales, nu=2.5)
        if k.kind == "matern52"
        else RBF(length_scale=k.lengthscales)
    )
    return ConstantKernel(k.signal_var) * base + WhiteKernel(k.noise_var)


def sk_theta_to_ours(theta_sk: np.ndarray) -> np.ndarray:
    """sklearn orders theta as [log s2, log l_1..l_q, log noise]."""
    return np.r_[theta_sk[1:-1], theta_sk[0], theta_sk[-1]]


def dense_lml(kernel: Kernel, X: np.ndarray, r: np.ndarray) -> float:
    C = kernel_matrix(kernel, X, X) + kernel.noise_var * np.eye(len(r))
    c = cho_factor(C, lower=True)
    return float(
        -0.5 * r @ cho_solve(c, r) - np.log(np.diag(c[0])).sum() - 0.5 * len(r) * np.log(2 * np.pi)
    )


@pytest.fixture
def data():
    rng = np.random.default_rng(0)
    K, q = 60, 3
    X_all = rng.uniform(0, 1, size=(K, q))
    prior = rng.normal(size=K)
    idx = rng.choice(K, size=25, replace=False)
    y = prior[idx] + np.sin(3 * X_all[idx]).sum(1) + 0.1 * rng.normal(size=25)
    return X_all, prior, idx, y


@pytest.mark.parametrize("kind", KINDS)
def test_kernel_matrix_matches_sklearn(kind):
    rng = np.random.default_rng(1)
    k = Kernel(kind, [0.3, 0.7], 1.7, 0.1)
    X1, X2 = rng.uniform(size=(7, 2)), rng.uniform(size=(5, 2))
    ref = sk_kernel(k).k1(X1, X2)
    np.testing.assert_allclose(kernel_matrix(k, X1, X2), ref, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("kind", KINDS)
def test_predict_and_lml_match_sklearn(kind, data):
    X_all, prior, idx, y = data
    k = Kernel(kind, [0.4, 0.6, 0.9], 1.3, 0.05)
    gp = GaussianProcess(k, X_all, prior)
    for i, yi in zip(idx, y, strict=True):
        gp.observe(i, yi)
    mean, var = gp.predict()

    sk = GaussianProcessRegressor(kernel=sk_kernel(k), optimizer=None, alpha=0.0)
    sk.fit(X_all[idx], y - prior[idx])
    m_sk, s_sk = sk.predict(X_all, return_std=True)
    np.testing.assert_allclose(mean, m_sk + prior, atol=1e-6)
    # sklearn's std includes the WhiteKernel noise on the diagonal of k(X*, X*)
    np.testing.assert_allclose(var + k.noise_var, s_sk**2, atol=1e-6)
    assert np.all(var >= 0)

    assert gp.n_obs == len(y)
    np.testing.assert_allclose(gp.log_marginal(), sk.log_marginal_likelihood_value_, rtol=1e-9)
    lml = log_marginal_likelihood(k.theta, kind, [X_all[idx]], [y - prior[idx]])[0]
    np.testing.assert_allclose(lml, sk.log_marginal_likelihood_value_, rtol=1e-9)


@pytest.mark.parametrize("kind", KINDS)
def test_gradient_matches_sklearn_and_finite_differences(kind):
    rng = np.random.default_rng(2)
    Xb = [rng.uniform(size=(n, 2)) for n in (5, 12, 20, 20, 23, 1)]
    rb = [rng.normal(size=len(x)) for x in Xb]
    theta = np.log([0.3, 0.8, 1.5, 0.2])
    value, grad = log_marginal_likelihood(theta, kind, Xb, rb)
    assert log_marginal_likelihood(theta, kind, Xb, rb, eval_gradient=False) == pytest.approx(
        value, rel=1e-12
    )

    eps = 1e-6
    fd = np.array(
        [
            (
                log_marginal_likelihood(theta + eps * e, kind, Xb, rb, False)
                - log_marginal_likelihood(theta - eps * e, kind, Xb, rb, False)
            )
            / (2 * eps)
            for e in np.eye(len(theta))
        ]
    )
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-6)

    # single block: value and gradient equal sklearn's
    gpr = GaussianProcessRegressor(
        sk_kernel(Kernel.from_theta(kind, theta)), optimizer=None, alpha=0.0
    )
    gpr.fit(Xb[2], rb[2])
    v_sk, g_sk = gpr.log_marginal_likelihood(gpr.kernel.theta, eval_gradient=True)
    v, g = log_marginal_likelihood(theta, kind, [Xb[2]], [rb[2]])
    np.testing.assert_allclose(v, v_sk, rtol=1e-10)
    np.testing.assert_allclose(g, sk_theta_to_ours(g_sk), rtol=1e-8, atol=1e-10)


@pytest.mark.parametrize("kind", KINDS)
def test_block_diagonal_equals_sum_of_blocks(kind):
    rng = np.random.default_rng(3)
    sizes = [3, 20, 20, 21, 17, 40, 8, 0]  # mixed sizes exercise padding; empty ignored
    Xb = [rng.uniform(size=(n, 2)) for n in sizes]
    rb = [rng.normal(size=n) for n in sizes]
    k = Kernel(kind, [0.25, 0.5], 0.8, 0.03)
    total, grad = log_marginal_likelihood(k.theta, kind, Xb, rb)
    parts = [
        log_marginal_likelihood(k.theta, kind, [x], [r])
        for x, r in zip(Xb, rb, strict=True)
        if len(r)
    ]
    np.testing.assert_allclose(total, sum(p[0] for p in parts), rtol=1e-10)
    np.testing.assert_allclose(grad, sum(p[1] for p in parts), rtol=1e-8)
    dense = sum(dense_lml(k, x, r) for x, r in zip(Xb, rb, strict=True) if len(r))
    np.testing.assert_allclose(total, dense, rtol=1e-10)

    blocks = pack_blocks(Xb, rb)  # pre-packed: same numbers, reusable across theta
    assert blocks.n_blocks == 7 and blocks.n_total == sum(sizes) and blocks.q == 2
    for _ in range(2):
        v, g = log_marginal_likelihood(k.theta, kind, blocks)
        np.testing.assert_allclose(v, total, rtol=1e-12)
        np.testing.assert_allclose(g, grad, rtol=1e-10)
    with pytest.raises(ValueError):
        log_marginal_likelihood(k.theta, kind, blocks, rb)


@pytest.mark.parametrize("kind", KINDS)
def test_incremental_equals_batch_posterior_with_repeats(kind):
    rng = np.random.default_rng(4)
    K = 40
    X_all = rng.uniform(size=(K, 2))
    prior = rng.normal(size=K)
    k = Kernel(kind, [0.3, 0.5], 2.0, 1e-3)
    idx = rng.integers(0, 10, size=30)  # only 10 distinct candidates: many repeats
    y = rng.normal(size=30)
    gp = GaussianProcess(k, X_all, prior)
    for t, (i, yi) in enumerate(zip(idx, y, strict=True)):
        gp.observe(i, yi)
        if t == 14:
            snapshot = gp.copy()
    mean, var = gp.predict()

    Xo, r = X_all[idx], y - prior[idx]
    c = cho_factor(kernel_matrix(k, Xo, Xo) + k.noise_var * np.eye(30), lower=True)
    Ks = kernel_matrix(k, X_all, Xo)
    np.testing.assert_allclose(mean, prior + Ks @ cho_solve(c, r), atol=1e-8)
    np.testing.assert_allclose(
        var, np.maximum(k.signal_var - np.sum(Ks * cho_solve(c, Ks.T).T, 1), 0), atol=1e-8
    )
    np.testing.assert_allclose(gp.chol, np.tril(c[0]), atol=1e-8)
    np.testing.assert_allclose(gp.log_marginal(), dense_lml(k, Xo, r), rtol=1e-10)
    np.testing.assert_array_equal(gp.obs_idx, idx)

    assert snapshot.n_obs == 15  # copy is independent of later observations
    np.testing.assert_allclose(snapshot.log_marginal(), dense_lml(k, Xo[:15], r[:15]), rtol=1e-10)
    gp.reset()
    assert gp.n_obs == 0 and gp.log_marginal() == 0.0
    np.testing.assert_array_equal(gp.predict()[0], prior)
    np.testing.assert_array_equal(gp.predict()[1], np.full(K, k.signal_var))


def test_tiny_noise_repeated_index_is_stable():
    X_all = np.linspace(0, 1, 5)[:, None]
    gp = GaussianProcess(Kernel("se", [0.5], 1.0, 1e-14), X_all, np.zeros(5))
    for _ in range(5):
        gp.observe(2, 1.0)
    mean, var = gp.predict()
    assert np.all(np.isfinite(mean)) and np.all(var >= 0)
    assert mean[2] == pytest.approx(1.0, abs=1e-5)


@pytest.mark.parametrize("kind", KINDS)
def test_mle_recovers_hyperparameters(kind):
    rng = np.random.default_rng(5)
    true = Kernel(kind, [0.2, 0.5], 1.5, 0.05)
    Xb, rb = [], []
    for _ in range(150):
        X = rng.uniform(size=(20, 2))
        C = kernel_matrix(true, X, X) + true.noise_var * np.eye(20)
        Xb.append(X)
        rb.append(np.linalg.cholesky(C) @ rng.normal(size=20))
    fit = fit_kernel(kind, Xb, rb, n_restarts=2, rng=0)
    assert fit.kind == kind
    np.testing.assert_allclose(fit.lengthscales, true.lengthscales, rtol=0.3)
    assert fit.signal_var == pytest.approx(true.signal_var, rel=0.3)
    assert fit.noise_var == pytest.approx(true.noise_var, rel=0.3)
    lml_fit = log_marginal_likelihood(fit.theta, kind, Xb, rb, False)
    assert lml_fit >= log_marginal_likelihood(true.theta, kind, Xb, rb, False)
    b = default_bounds(2)
    assert np.all(fit.theta >= b[:, 0]) and np.all(fit.theta <= b[:, 1])


def test_kernel_theta_roundtrip_and_validation():
    k = Kernel("matern52", [0.5, 2.0], 3.0, 0.1)
    assert Kernel.from_theta("matern52", k.theta) == k
    np.testing.assert_allclose(k.theta, np.log([0.5, 2.0, 3.0, 0.1]))
    with pytest.raises(ValueError, match="lengthscales"):
        Kernel("se", [0.5, -1.0], 1.0, 0.1)
    with pytest.raises(ValueError, match="lengthscales"):
        Kernel("se", [[0.5]], 1.0, 0.1)
    with pytest.raises(ValueError, match="signal_var"):
        Kernel("se", [0.5], 0.0, 0.1)
    with pytest.raises(ValueError, match="noise_var"):
        Kernel("se", [0.5], 1.0, -0.1)
    with pytest.raises(ValueError, match="unknown kernel kind"):
        Kernel("rbf", [0.5], 1.0, 0.1)
    with pytest.raises(ValueError):
        Kernel.from_theta("se", [0.0, 0.0])


def test_bad_shapes_raise():
    k = Kernel("se", [0.5, 0.5], 1.0, 0.1)
    X = np.zeros((4, 2))
    with pytest.raises(ValueError):
        kernel_matrix(k, np.zeros((4, 3)), X)
    with pytest.raises(ValueError):
        GaussianProcess(k, np.zeros((4, 3)), np.zeros(4))
    with pytest.raises(ValueError):
        GaussianProcess(k, X, np.zeros(5))
    gp = GaussianProcess(k, X, np.zeros(4))
    with pytest.raises(IndexError):
        gp.observe(4, 1.0)
    with pytest.raises(ValueError):
        gp.observe(0, np.nan)
    with pytest.raises(ValueError):
        log_marginal_likelihood(k.theta, "se", [X], [np.zeros(3)])
    with pytest.raises(ValueError):
        log_marginal_likelihood(k.theta, "se", [X, np.zeros((3, 1))], [np.zeros(4), np.zeros(3)])
    with pytest.raises(ValueError):
        log_marginal_likelihood(k.theta[:-1], "se", [X], [np.zeros(4)])
    with pytest.raises(ValueError):
        log_marginal_likelihood(k.theta, "se", [X], [])
    with pytest.raises(ValueError):
        log_marginal_likelihood(k.theta, "se", [X])
    with pytest.raises(ValueError):
        log_marginal_likelihood(k.theta, "se", [np.full((4, 2), np.inf)], [np.zeros(4)])
    with pytest.raises(ValueError, match="unknown kernel kind"):
        log_marginal_likelihood(k.theta, "rbf", [X], [np.zeros(4)])
    with pytest.raises(ValueError):
        fit_kernel("se", [X], [np.zeros(4)], bounds=np.zeros((3, 2)))
