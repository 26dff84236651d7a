"""Tests for clusterte.priors: GLS coefficients, statistics, condition priors, persistence."""

import json

import numpy as np
import pytest
from scipy.linalg import block_diag
from scipy.stats import multivariate_normal

from clusterte.dp import synthetic_problem
from clusterte.gp import Kernel, kernel_matrix, log_marginal_likelihood
from clusterte.priors import (
    ClusterModel,
    ClusterPrior,
    CoefficientFit,
    Experience,
    ExperienceBlocks,
    as_experiences,
    coefficient_prior_variance,
    collapsed_loglik,
    condition_coefficients,
    condition_logliks,
    design_matrix,
    loglik_from_stats,
    prior_mean,
    solve_coefficients,
)


@pytest.fixture(scope="module")
def problem():
    return synthetic_problem(n_policies=120, n_sim=8, n_clusters=2, per_cluster=4, seed=3)


def kernels3(kind="matern52", q=2):
    return (
        Kernel(kind, np.full(q, 0.5), 1e-3, 4e-4),
        Kernel(kind, np.linspace(0.3, 0.9, q), 2e-3, 3e-4),
        Kernel(kind, np.full(q, 1.5), 5e-4, 5e-4),
    )


def random_experiences(rng, K, lengths):
    exps = []
    for i, n in enumerate(lengths):
        p = rng.integers(0, K, size=n)
        if n > 2:
            p[1] = p[0]  # a repeated policy inside one experience
        exps.append(Experience(f"e{i}", p, rng.normal(0.1, 0.2, size=(n, 3))))
    return exps


def gls_coefficients(exps, problem, kernels, prior_var, prior_mean=None):
    """GLS / MAP coefficients (3, R) of pooled experiences through the public API."""
    st = ExperienceBlocks(exps, problem.features, problem.intact, problem.vectors).stats(kernels)
    return solve_coefficients(st.A.sum(0), st.b.sum(0), prior_var, prior_mean)


def residual_blocks(exps, problem, alpha, d):
    """Inputs and residuals ``y - mu`` (dimension ``d``) of each non-empty experience."""
    X_blocks, r_blocks = [], []
    for e in exps:
        if e.n:
            phi = design_matrix(problem.vectors, e.policy_ids)[d]  # (n, R)
            X_blocks.append(problem.features[e.policy_ids])
            r_blocks.append(e.outcomes[:, d] - problem.intact[e.policy_ids, d] - phi @ alpha[d])
    return X_blocks, r_blocks


def dense_block_cov(kernel, features, exps):
    return block_diag(
        *[
            kernel_matrix(kernel, features[e.policy_ids], features[e.policy_ids])
            + kernel.noise_var * np.eye(e.n)
            for e in exps
        ]
    )


@pytest.mark.parametrize("kind", ["matern52", "se"])
def test_block_stats_equal_dense_gls_quantities(problem, kind):
    rng = np.random.default_rng(0)
    exps = random_experiences(rng, 120, [7, 7, 4])
    blocks = ExperienceBlocks(exps, problem.features, problem.intact, problem.vectors)
    ks = kernels3(kind)
    st = blocks.stats(ks)
    assert st.A.shape == (3, 3, blocks.R, blocks.R) and st.s.shape == (3, 3)
    for i, e in enumerate(exps):
        Phi = design_matrix(problem.vectors, e.policy_ids)
        for d in range(3):
            Kd = dense_block_cov(ks[d], problem.features, [e])
            Ki = np.linalg.inv(Kd)
            r = e.outcomes[:, d] - problem.intact[e.policy_ids, d]
            np.testing.assert_allclose(st.A[i, d], Phi[d].T @ Ki @ Phi[d], rtol=1e-8, atol=1e-8)
            np.testing.assert_allclose(st.b[i, d], Phi[d].T @ Ki @ r, rtol=1e-8, atol=1e-8)
            assert st.s[i, d] == pytest.approx(r @ Ki @ r, rel=1e-8)
            want_c = np.linalg.slogdet(Kd)[1] + e.n * np.log(2 * np.pi)
            assert st.c[i, d] == pytest.approx(want_c, rel=1e-10)


@pytest.mark.parametrize("kind", ["matern52", "se"])
def test_stats_loglik_matches_gp_log_marginal(problem, kind):
    rng = np.random.default_rng(1)
    exps = random_experiences(rng, 120, [5, 9, 9, 12, 1])
    blocks = ExperienceBlocks(exps, problem.features, problem.intact, problem.vectors)
    ks = kernels3(kind)
    st = blocks.stats(ks)
    alpha = rng.normal(0, 0.1, size=(3, blocks.R))
    ll = loglik_from_stats(st.A, st.b, st.s, st.c, alpha)  # (E,)
    for i in range(len(exps)):
        want = 0.0
        for d in range(3):
            Xb, rb = residual_blocks([exps[i]], problem, alpha, d)
            want += log_marginal_likelihood(ks[d].theta, ks[d].kind, Xb, rb, eval_gradient=False)
        assert ll[i] == pytest.approx(want, rel=1e-9, abs=1e-8)


def test_gls_coefficients_equal_dense_formula(problem):
    rng = np.random.default_rng(2)
    exps = random_experiences(rng, 120, [6, 11, 11, 17, 3, 20])
    ks = kernels3("se")
    R = problem.vectors.shape[1] + 1
    lam = rng.uniform(0.01, 0.2, size=(3, R))
    m0 = rng.normal(0, 0.05, size=(3, R))
    got = gls_coefficients(exps, problem, ks, lam, prior_mean=m0)
    P = np.concatenate([e.policy_ids for e in exps])
    Y = np.concatenate([e.outcomes for e in exps])
    Phi = design_matrix(problem.vectors, P)  # (3, N, R)
    for d in range(3):
        S = dense_block_cov(ks[d], problem.features, exps)
        r = Y[:, d] - problem.intact[P, d]
        Si = np.linalg.inv(S)
        prec = Phi[d].T @ Si @ Phi[d] + np.diag(1 / lam[d])
        want = np.linalg.solve(prec, Phi[d].T @ Si @ r + m0[d] / lam[d])
        np.testing.assert_allclose(got[d], want, rtol=1e-8, atol=1e-10)
    # zero prior mean is the default
    got0 = gls_coefficients(exps, problem, ks, lam)
    assert not np.allclose(got0, got)


def test_incremental_add_remove_equals_refit(problem):
    rng = np.random.default_rng(3)
    exps = random_experiences(rng, 120, [8, 8, 13, 20, 5, 8])
    blocks = ExperienceBlocks(exps, problem.features, problem.intact, problem.vectors)
    ks = kernels3()
    st = blocks.stats(ks)
    lam = coefficient_prior_variance(problem.intact, problem.vectors, problem.sim_outcomes)
    fit = CoefficientFit(st, lam, members=[0, 1, 2, 3])
    fit.add(4)
    fit.remove(1)
    fit.add(5)
    fit.remove(0)
    fit.add(1)
    members = sorted(fit.members)
    assert members == [1, 2, 3, 4, 5]
    want = gls_coefficients([exps[i] for i in members], problem, ks, lam)
    np.testing.assert_allclose(fit.alpha, want, rtol=1e-9, atol=1e-12)
    with pytest.raises(ValueError):
        fit.add(2)
    with pytest.raises(ValueError):
        fit.remove(0)
    # scoring through the accumulator agrees with the stats helper
    np.testing.assert_allclose(
        fit.loglik(0), loglik_from_stats(st.A[0], st.b[0], st.s[0], st.c[0], want), rtol=1e-9
    )


def test_condition_coefficients_reconstruct_sim_outcomes(problem):
    cond = condition_coefficients(problem.intact, problem.vectors, problem.sim_outcomes)
    M = problem.sim_outcomes.shape[0]
    assert cond.shape == (M + 1, 3, problem.vectors.shape[1] + 1)
    np.testing.assert_array_equal(cond[0], 0.0)
    for m in range(M):  # the synthetic shifts lie exactly in the rank-(h+1) basis span
        np.testing.assert_allclose(
            prior_mean(cond[m + 1], problem.intact, problem.vectors),
            problem.sim_outcomes[m],
            atol=1e-10,
        )


def test_coefficient_prior_variance_scales_with_singular_values(problem):
    M = problem.sim_outcomes.shape[0]
    r = problem.vectors.shape[1]
    lam = coefficient_prior_variance(
        problem.intact, problem.vectors, problem.sim_outcomes, scale=1.5
    )
    want = 1.5**2 * problem.singular_values[:, :r] ** 2 / M
    np.testing.assert_allclose(lam[:, :r], want, rtol=1e-6)
    shifts = problem.sim_outcomes - problem.intact
    np.testing.assert_allclose(lam[:, r], 1.5**2 * np.mean(shifts**2, axis=(0, 1)))
    assert np.all(np.diff(lam[:, :r], axis=1) <= 1e-15)  # strong directions get more variance
    fixed = coefficient_prior_variance(
        problem.intact, problem.vectors, problem.sim_outcomes, var=0.3
    )
    np.testing.assert_array_equal(fixed, np.full((3, r + 1), 0.3))


def test_marginal_condition_loglik_equals_dense(problem):
    rng = np.random.default_rng(4)
    exps = random_experiences(rng, 120, [7, 12])
    blocks = ExperienceBlocks(exps, problem.features, problem.intact, problem.vectors)
    ks = kernels3()
    st = blocks.stats(ks)
    cond = condition_coefficients(problem.intact, problem.vectors, problem.sim_outcomes)
    lam = coefficient_prior_variance(problem.intact, problem.vectors, problem.sim_outcomes)
    plug = condition_logliks(st, cond)
    marg = condition_logliks(st, cond, lam)
    for i, e in enumerate(exps):
        Phi = design_matrix(problem.vectors, e.policy_ids)
        for m in (0, 3):
            want_p = want_m = 0.0
            for d in range(3):
                Kd = dense_block_cov(ks[d], problem.features, [e])
                mu = problem.intact[e.policy_ids, d] + Phi[d] @ cond[m, d]
                y = e.outcomes[:, d]
                want_p += multivariate_normal(mu, Kd).logpdf(y)
                want_m += multivariate_normal(mu, Kd + Phi[d] @ np.diag(lam[d]) @ Phi[d].T).logpdf(
                    y
                )
            assert plug[i, m] == pytest.approx(want_p, rel=1e-9)
            assert marg[i, m] == pytest.approx(want_m, rel=1e-9)


@pytest.mark.parametrize("rule", [None, "marginal"])
def test_best_condition_prior_picks_matching_condition(problem, rule):
    # the DP's new-cluster rule: the condition with the highest (plug-in or marginal) GP log
    # marginal of the experience under the default kernels
    rng = np.random.default_rng(5)
    m = 5  # sim condition index 5 -> source 6
    p = rng.integers(0, 120, size=18)
    y = problem.sim_outcomes[m, p] + rng.normal(0, 0.01, size=(18, 3))
    y0 = problem.intact[p] + rng.normal(0, 0.01, size=(18, 3))  # an intact robot
    ks = kernels3()
    lam = (
        None
        if rule is None
        else coefficient_prior_variance(problem.intact, problem.vectors, problem.sim_outcomes)
    )
    blocks = ExperienceBlocks(
        [Experience("x", p, y), (p, y0)], problem.features, problem.intact, problem.vectors
    )
    cond = condition_coefficients(problem.intact, problem.vectors, problem.sim_outcomes)
    ll = condition_logliks(blocks.stats(ks), cond, lam)
    assert ll.shape == (2, problem.sim_outcomes.shape[0] + 1) and np.all(np.isfinite(ll))
    source = int(np.argmax(ll[0]))
    assert source == m + 1
    prior = ClusterPrior(cond[source], ks, 1.0, ("x",), source)
    np.testing.assert_allclose(
        prior.mean(problem.intact, problem.vectors), problem.sim_outcomes[m], atol=1e-10
    )
    assert int(np.argmax(ll[1])) == 0
    np.testing.assert_array_equal(cond[0], 0.0)


def test_collapsed_loglik_equals_dense(problem):
    rng = np.random.default_rng(8)
    exps = random_experiences(rng, 120, [6, 9, 9, 4])
    ks = kernels3()
    blocks = ExperienceBlocks(exps, problem.features, problem.intact, problem.vectors)
    lam = coefficient_prior_variance(problem.intact, problem.vectors, problem.sim_outcomes)
    center = condition_coefficients(problem.intact, problem.vectors, problem.sim_outcomes)[3]
    P = np.concatenate([e.policy_ids for e in exps])
    Y = np.concatenate([e.outcomes for e in exps])
    Phi = design_matrix(problem.vectors, P)
    want = 0.0
    for d in range(3):
        cov = dense_block_cov(ks[d], problem.features, exps) + Phi[d] @ np.diag(lam[d]) @ Phi[d].T
        mean = problem.intact[P, d] + Phi[d] @ center[d]
        want += multivariate_normal(mean, cov).logpdf(Y[:, d])
    assert collapsed_loglik(blocks.stats(ks), lam, center) == pytest.approx(want, rel=1e-9)


def make_model(problem):
    R = problem.vectors.shape[1] + 1
    rng = np.random.default_rng(6)
    clusters = [
        ClusterPrior(rng.normal(size=(3, R)), kernels3(), 0.75, ("a", "b", "c"), source=2),
        ClusterPrior(rng.normal(size=(3, R)), kernels3("se"), 0.25, ("d",), source=None),
    ]
    return ClusterModel(
        clusters=clusters,
        rank=R - 1,
        kernel_kind="matern52",
        feature_spec={"kind": "descriptor", "dims": [0, 1]},
        repertoire_id="rep-123",
        experience_ids=["a", "b", "c", "d"],
        dp_alpha=5.02,
        trace=[{"sweep": 0, "log_prob": -12.5, "n_clusters": 2, "seconds": 0.1}],
        prior_var=rng.uniform(0.1, 1, size=(3, R)),
        best_sweep=0,
        config={"seed": 1},
    )


def test_model_save_load_roundtrip(problem, tmp_path):
    model = make_model(problem)
    out = model.save(tmp_path / "m")
    assert sorted(p.name for p in out.iterdir()) == ["model.json", "model.npz"]
    loaded = ClusterModel.load(tmp_path / "m")
    assert loaded == model
    np.testing.assert_array_equal(
        loaded.prior_means(problem.intact, problem.vectors),
        model.prior_means(problem.intact, problem.vectors),
    )
    for a, b in zip(loaded.clusters, model.clusters, strict=True):
        assert a.kernels == b.kernels and a.source == b.source
    np.testing.assert_array_equal(loaded.assignment(["d", "a", "zz"]), [1, 0, -1])
    # a json that does not belong to the npz is detected
    meta = json.loads((out / "model.json").read_text())
    meta["npz_sha256"] = "0" * 64
    (out / "model.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="does not match"):
        ClusterModel.load(out)


def test_prior_means_match_formula(problem):
    model = make_model(problem)
    mus = model.prior_means(problem.intact, problem.vectors)
    C, K = 2, problem.intact.shape[0]
    assert mus.shape == (C, K, 3)
    r = model.rank
    for c, cl in enumerate(model.clusters):
        for d in range(3):
            want = problem.intact[:, d] + cl.alpha[d, :r] @ problem.vectors[d] + cl.alpha[d, r]
            np.testing.assert_allclose(mus[c, :, d], want, atol=1e-12)
        np.testing.assert_allclose(mus[c], cl.mean(problem.intact, problem.vectors), atol=1e-12)


def test_as_experiences_forms_and_validation():
    p, y = np.array([1, 2]), np.zeros((2, 3))
    exps = as_experiences(
        [Experience("a", p, y), {"experience_id": "b", "policy_ids": p, "outcomes": y}, ("c", p, y)]
    )
    assert [e.id for e in exps] == ["a", "b", "c"]
    assert [e.id for e in as_experiences([(p, y), (p, y)])] == ["0", "1"]
    with pytest.raises(ValueError, match="duplicate"):
        as_experiences([("a", p, y), ("a", p, y)])
    with pytest.raises(ValueError, match="shape"):
        Experience("bad", p, np.zeros((3, 3)))


def test_solve_coefficients_batched():
    rng = np.random.default_rng(7)
    A = rng.normal(size=(4, 3, 5, 5))
    A = A @ np.swapaxes(A, -1, -2)
    b = rng.normal(size=(4, 3, 5))
    lam = rng.uniform(0.5, 2, size=(3, 5))
    got = solve_coefficients(A, b, lam)
    for i in range(4):
        for d in range(3):
            np.testing.assert_allclose(
                got[i, d], np.linalg.solve(A[i, d] + np.diag(1 / lam[d]), b[i, d]), rtol=1e-10
            )


def test_fit_shared_kernels_recovers_noise_and_which_mean_explains_each_experience():
    """rte_fleet / sim_mixture_fleet (issue #22): fixed means, kernels learned from the fleet."""
    from clusterte.gp import Kernel, default_bounds, kernel_matrix
    from clusterte.priors import fit_shared_kernels

    rng = np.random.default_rng(3)
    K, q = 80, 2
    X = rng.uniform(-1, 1, (K, q))
    means = rng.normal(0, 0.3, (2, K, 3))
    truth = Kernel("se", np.array([0.5, 0.5]), 0.01, 0.02**2)
    cov = kernel_matrix(truth, X, X) + truth.noise_var * np.eye(K)
    L = np.linalg.cholesky(cov + 1e-10 * np.eye(K))
    exps, source = [], []
    for e in range(30):
        c = e % 2
        pids = rng.choice(K, 20, replace=False)
        y = means[c] + np.stack([L @ rng.standard_normal(K) for _ in range(3)], axis=1)
        exps.append((f"e{e}", pids, y[pids]))
        source.append(c)
    start = tuple(Kernel("se", np.array([0.2, 0.2]), 0.05, 0.01) for _ in range(3))
    fit = fit_shared_kernels(exps, X, means, start, default_bounds(q), iterations=2)
    np.testing.assert_array_equal(fit.assignment, source)
    for k in fit.kernels:
        assert k.kind == "se"
        assert 0.5 * truth.noise_var < k.noise_var < 2.0 * truth.noise_var
    # One mean (rte_fleet): everyone's residuals from it; the fit explains the data worse.
    one = fit_shared_kernels(exps, X, means[:1], start, default_bounds(q))
    assert (one.assignment == 0).all() and one.log_marginal < fit.log_marginal
    with pytest.raises(ValueError, match="means must have shape"):
        fit_shared_kernels(exps, X, means[0], start, default_bounds(q))
