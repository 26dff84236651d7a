"""The second DP (sub-clusters) and its pooled GP posteriors (seed §5)."""

from __future__ import annotations

import copy

import numpy as np
import pytest
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import ConstantKernel, Matern, WhiteKernel
from sklearn.metrics import adjusted_rand_score

from clusterte.adapt.agents import Component, MixtureAgent, subcluster_components
from clusterte.dp import (
    DPConfig,
    PooledPosterior,
    SubclusterConfig,
    batch_posterior,
    fit_subclusters,
    gibbs_cluster,
    synthetic_problem,
)
from clusterte.gp import GaussianProcess, Kernel
from clusterte.priors import ClusterModel, Experience, PooledData


def first_level(prob):
    model, _ = gibbs_cluster(
        prob.experiences,
        prob.features,
        prob.intact,
        prob.vectors,
        prob.sim_outcomes,
        DPConfig(sweeps=5, burn_in=1, seed=0),
    )
    return model


@pytest.fixture(scope="module")
def two_level():
    """3 situations x 2 environments each (smooth deviations outside the linear model)."""
    prob = synthetic_problem(
        n_policies=200,
        n_clusters=3,
        per_cluster=16,
        sub_per_cluster=2,
        sub_scale=0.02,
        env_scale=0.3,
        noise=0.01,
        seed=2,
    )
    return prob, first_level(prob)


def _kernel(d: int = 0) -> Kernel:
    return Kernel("matern52", np.array([0.6, 0.9]), 0.04 + 0.01 * d, 1e-3)


def small_gp(seed: int, K: int):
    """A generator, K random 2-D inputs, a random prior mean (K, 3) and 3 kernels."""
    rng = np.random.default_rng(seed)
    X = rng.uniform(-1, 1, (K, 2))
    prior = rng.normal(0, 0.1, (K, 3))
    return rng, X, prior, tuple(_kernel(d) for d in range(3))


def test_pooled_data_pools_per_policy():
    a = Experience("a", [3, 1, 3], [[1.0, 0, 0], [2.0, 0, 0], [3.0, 0, 0]])
    b = Experience("b", [1], [[4.0, 1, 1]])
    pooled = PooledData.from_experiences([a, b])
    np.testing.assert_array_equal(pooled.policy_ids, [1, 3])
    np.testing.assert_array_equal(pooled.count, [2, 2])
    np.testing.assert_allclose(pooled.mean[:, 0], [3.0, 2.0])
    assert pooled.n_observations == 4
    np.testing.assert_allclose(pooled.noise_var(np.array([0.2, 0.2, 0.2]))[:, 0], [0.1, 0.1])
    with pytest.raises(ValueError, match="distinct"):
        PooledData([1, 1], np.zeros((2, 3)), [1, 1])


def test_pooled_posterior_equals_batch_gp_posterior_on_pooled_data():
    K = 40
    rng, X, prior, kernels = small_gp(0, K)
    # three experiences with repeated policies (within and across experiences)
    exps = [
        Experience(f"e{i}", p, rng.normal(0, 0.2, (len(p), 3)))
        for i, p in enumerate([[0, 1, 2, 2], [2, 5, 7], [1, 1, 9, 30]])
    ]
    post = PooledPosterior(kernels, X, prior, PooledData.from_experiences(exps))
    ids = np.concatenate([e.policy_ids for e in exps])
    ys = np.concatenate([e.outcomes for e in exps])
    for d in range(3):
        mean, cov = batch_posterior(kernels[d], X, prior[:, d], ids, ys[:, d])
        np.testing.assert_allclose(post.mean[:, d], mean, atol=1e-10)
        np.testing.assert_allclose(post.var[:, d], np.diag(cov), atol=1e-10)
        np.testing.assert_allclose(post.covariance(np.arange(K))[d], cov, atol=1e-10)
        # ... and scikit-learn's GP on the raw pooled points (fixed kernel, zero-mean residual)
        k = kernels[d]
        sk = GaussianProcessRegressor(
            ConstantKernel(k.signal_var, "fixed")
            * Matern(length_scale=k.lengthscales, length_scale_bounds="fixed", nu=2.5)
            + WhiteKernel(k.noise_var, "fixed"),
            optimizer=None,
        ).fit(X[ids], ys[:, d] - prior[ids, d])
        np.testing.assert_allclose(post.mean[:, d], sk.predict(X) + prior[:, d], atol=1e-8)


def test_log_predictive_is_the_ratio_of_batch_marginals():
    """log p(y_new | pooled) = log p(pooled + new) - log p(pooled) of the raw observations."""
    rng, X, prior, kernels = small_gp(1, 30)
    old = [Experience("a", [0, 3, 3, 8], rng.normal(0, 0.2, (4, 3)))]
    new = Experience("b", [3, 4, 8], rng.normal(0, 0.2, (3, 3)))

    def raw_lml(exps):
        total = 0.0
        for d in range(3):
            gp = GaussianProcess(kernels[d], X, prior[:, d])
            for e in exps:
                for i, y in zip(e.policy_ids, e.outcomes[:, d], strict=True):
                    gp.observe(int(i), float(y))
            total += gp.log_marginal()
        return total

    post = PooledPosterior(kernels, X, prior, PooledData.from_experiences(old))
    expected = raw_lml(old + [new]) - raw_lml(old)
    assert post.log_predictive(new.policy_ids, new.outcomes) == pytest.approx(expected, abs=1e-8)


def test_subclusters_recover_a_planted_two_level_structure(two_level):
    prob, model = two_level
    ids = [e.id for e in prob.experiences]
    assert adjusted_rand_score(prob.labels, model.assignment(ids)) >= 0.9
    subs = fit_subclusters(
        model, prob.experiences, prob.features, prob.intact, prob.vectors, SubclusterConfig()
    )
    where = {m: j for j, s in enumerate(subs) for m in s.members}
    assert sorted(where) == sorted(ids)  # a partition of every experience
    sub_of = np.array([where[i] for i in ids])
    environment = prob.labels * 10 + prob.sub_labels
    assert adjusted_rand_score(environment, sub_of) >= 0.9
    # the weights of a cluster's sub-clusters and its "new" share sum to 1
    for c in range(model.n_clusters):
        mine = [s for s in subs if s.cluster == c]
        n_c = sum(len(s.members) for s in mine)
        assert sum(s.weight for s in mine) + 1.0 / (n_c + 1.0) == pytest.approx(1.0)
        assert all(len(s.pooled_members) <= SubclusterConfig().max_pooled for s in mine)


def test_one_environment_per_situation_changes_little():
    """Nothing beyond the cluster's mean to learn: the pooled posteriors stay near the prior.

    (The partition itself may fragment then: the CRP is nearly indifferent when pooling does
    not help.)"""
    prob = synthetic_problem(
        n_policies=200, n_clusters=3, per_cluster=16, env_scale=0.3, noise=0.01, seed=2
    )
    model = first_level(prob)
    subs = fit_subclusters(
        model, prob.experiences, prob.features, prob.intact, prob.vectors, SubclusterConfig()
    )
    means = model.prior_means(prob.intact, prob.vectors)
    for sub in subs:
        c = sub.cluster
        post = PooledPosterior(model.clusters[c].kernels, prob.features, means[c], sub.pooled)
        truth = prob.cluster_outcomes[np.bincount(prob.labels[model.assignment() == c]).argmax()]
        err_post = np.sqrt(((post.mean - truth) ** 2).mean())
        err_prior = np.sqrt(((means[c] - truth) ** 2).mean())
        assert abs(err_post - err_prior) < 0.1 * 0.01  # a tenth of the noise sd


def test_model_with_subclusters_round_trips(two_level, tmp_path):
    prob, model = two_level
    model.subclusters = fit_subclusters(
        model, prob.experiences, prob.features, prob.intact, prob.vectors, SubclusterConfig()
    )
    model.subcluster_alpha = 1.0
    model.vectors = prob.vectors
    model.finetuned = ClusterModel(model.clusters, model.rank, vectors=prob.vectors * 1.01)
    model.save(tmp_path / "m")
    back = ClusterModel.load(tmp_path / "m")
    assert back == model
    assert back.finetuned.vectors is not None
    assert back.subclusters[0].pooled.n == model.subclusters[0].pooled.n
    # a fine-tuned part from another save (a torn pair) is detected
    other = tmp_path / "other"
    ClusterModel(model.clusters[:1], model.rank).save(other)
    (tmp_path / "m" / "finetuned" / "model.json").write_bytes((other / "model.json").read_bytes())
    with pytest.raises(ValueError, match="finetuned/ does not match"):
        ClusterModel.load(tmp_path / "m")


def _sub_components(prob, model):
    """proposed_sub's components on ``model`` (w0 = 0.05): sub-clusters, prior means, kernels,
    components."""
    subs = fit_subclusters(
        model, prob.experiences, prob.features, prob.intact, prob.vectors, SubclusterConfig()
    )
    means = model.prior_means(prob.intact, prob.vectors)
    kernels = [c.kernels for c in model.clusters]
    comps = subcluster_components(
        means, kernels, model.weights, subs, 1.0, prob.intact, kernels[0], 0.05
    )
    return subs, means, kernels, comps


def test_subcluster_agent_starts_from_the_fleet_posterior_and_can_reject_it(two_level):
    prob, model = two_level
    subs, means, kernels, comps = _sub_components(prob, model)
    assert [c.label for c in comps][-1] == "intact"
    w = np.exp([c.log_weight for c in comps])
    assert w.sum() == pytest.approx(1.0)
    agent = MixtureAgent("proposed_sub", comps, prob.features)
    # before any observation: the sub-cluster components predict their pooled posterior
    j = next(i for i, c in enumerate(comps) if c.pooled is not None)
    cluster_label, sub_label = comps[j].label.split(".sub")
    c = int(cluster_label.removeprefix("cluster"))
    sub = [s for s in subs if s.cluster == c][int(sub_label)]
    post = PooledPosterior(kernels[sub.cluster], prob.features, means[sub.cluster], sub.pooled)
    gp_mean = np.stack([gp.predict()[0] for gp in agent.gps[j]], axis=1)
    np.testing.assert_allclose(gp_mean, post.mean, atol=1e-8)
    assert agent.log_evidence().tolist() == [0.0] * len(comps)
    # a robot in a situation no cluster knows (outcomes far off): the pooled components lose
    # weight to the plain priors (new sub-cluster) / intact prior
    for i in range(12):
        agent.observe(i, prob.intact[i] + np.array([0.5, -0.5, 0.3]))
    weights = agent.weights()
    pooled_w = sum(weights[i] for i, c in enumerate(comps) if c.pooled is not None)
    assert pooled_w < 0.5


def test_component_without_pooled_data_is_unchanged():
    rng = np.random.default_rng(3)
    X = rng.uniform(-1, 1, (20, 2))
    mean = rng.normal(0, 0.1, (20, 3))
    kernels = tuple(_kernel(d) for d in range(3))
    a = MixtureAgent("a", [Component(mean, kernels)], X)
    b = MixtureAgent("b", [Component(mean, kernels, pooled=PooledData.from_experiences([]))], X)
    for i in range(5):
        y = rng.normal(0, 0.1, 3)
        a.observe(i, y)
        b.observe(i, y)
    np.testing.assert_array_equal(a.predict()[0], b.predict()[0])
    np.testing.assert_array_equal(a.log_evidence(), b.log_evidence())


def test_gp_observe_with_own_noise_equals_repeated_observations():
    """One mean of n observations with noise / n = the n observations (same posterior)."""
    rng = np.random.default_rng(4)
    X = rng.uniform(-1, 1, (15, 2))
    k = _kernel()
    ys = rng.normal(0, 0.1, 4)
    many = GaussianProcess(k, X, np.zeros(15))
    for y in ys:
        many.observe(2, float(y))
    one = GaussianProcess(k, X, np.zeros(15))
    one.observe(2, float(ys.mean()), k.noise_var / len(ys))
    np.testing.assert_allclose(one.predict()[0], many.predict()[0], atol=1e-12)
    np.testing.assert_allclose(one.predict()[1], many.predict()[1], atol=1e-12)
    with pytest.raises(ValueError, match="noise_var"):
        one.observe(1, 0.0, -1.0)


def test_subcluster_table_purity_and_plot(two_level):
    import pandas as pd

    from clusterte.reclustering import subcluster_purity, subcluster_table
    from clusterte.report import plot_subclusters

    prob, model = two_level
    model.subclusters = fit_subclusters(
        model, prob.experiences, prob.features, prob.intact, prob.vectors, SubclusterConfig()
    )
    truth = pd.DataFrame(
        {
            "robot_id": [e.id for e in prob.experiences],
            "situation": [f"s{c}" for c in prob.labels],
        }
    )
    table = subcluster_table(model, truth)
    assert table["n"].sum() == len(prob.experiences)
    assert set(table["situation"]) == {"s0", "s1", "s2"}
    assert subcluster_purity(model, truth) == 1.0  # sub-clusters never mix situations here
    rng = np.random.default_rng(0)  # a truth the sub-clusters cannot follow
    wrong = truth.assign(situation=rng.choice(["s0", "s1", "s2"], len(truth)))
    assert subcluster_purity(model, wrong) < 0.9
    assert plot_subclusters(table).axes


def test_seed_keys_make_subclusters_independent_of_experience_ids(two_level):
    """Regression (#21): the pooled-member order was seeded by experience id (a code hash)."""
    prob, model = two_level
    config = SubclusterConfig(alpha=1.0, sweeps=2, max_pooled=3, seed=0)
    keys = {e.id: 7 * k for k, e in enumerate(prob.experiences)}
    rename = {e.id: f"{e.id}-epOTHER" for e in prob.experiences}
    renamed_exps = [Experience(rename[e.id], e.policy_ids, e.outcomes) for e in prob.experiences]
    renamed_model = copy.deepcopy(model)
    renamed_model.experience_ids = [rename[i] for i in model.experience_ids]
    for cluster in renamed_model.clusters:
        cluster.members = tuple(rename[m] for m in cluster.members)
    args = (prob.features, prob.intact, prob.vectors, config)
    a = fit_subclusters(model, prob.experiences, *args, seed_keys=keys)
    b = fit_subclusters(
        renamed_model,
        renamed_exps,
        *args,
        seed_keys={rename[i]: k for i, k in keys.items()},
    )
    assert [tuple(rename[m] for m in s.members) for s in a] == [s.members for s in b]
    assert [tuple(rename[m] for m in s.pooled_members) for s in a] == [s.pooled_members for s in b]
    for sa, sb in zip(a, b, strict=True):
        np.testing.assert_array_equal(sa.pooled.mean, sb.pooled.mean)
        assert sa.weight == sb.weight


def test_hybrid_falls_back_to_the_simulated_conditions_where_no_cluster_explains(two_level):
    """proposed_hybrid (issue #23): proposed_sub's fleet components with their weights, and
    the fallback mass w0 shared by sim_mixture's components; a robot that behaves like a
    simulated condition no cluster covers is predicted by that condition, not by RTE's prior."""
    from clusterte.adapt.agents import condition_components, with_sim_fallback

    prob, model = two_level
    _, means, kernels, fleet = _sub_components(prob, model)
    sim = condition_components(prob.intact, prob.sim_outcomes, kernels[0])
    hybrid = with_sim_fallback(fleet, sim, 0.05)
    assert [c.label for c in hybrid] == [c.label for c in fleet[:-1]] + [
        f"sim:{c.label}" for c in sim
    ]
    w = np.exp([c.log_weight for c in hybrid])
    assert w.sum() == pytest.approx(1.0)
    np.testing.assert_allclose(w[len(fleet) - 1 :], 0.05 / len(sim))
    np.testing.assert_allclose(w[: len(fleet) - 1], np.exp([c.log_weight for c in fleet[:-1]]))
    # No fleet: all the mass on the simulated mixture, equally weighted (sim_mixture).
    alone = with_sim_fallback([fleet[-1]], sim, 0.05)
    np.testing.assert_allclose(np.exp([c.log_weight for c in alone]), 1 / len(sim))

    # A robot that follows the simulated condition farthest from every cluster's prior.
    far = int(np.argmax([np.abs(means - s).mean(axis=(1, 2)).min() for s in prob.sim_outcomes]))
    truth = prob.sim_outcomes[far]
    errors = {}
    for name, comps in (("proposed_sub", fleet), ("proposed_hybrid", hybrid)):
        agent = MixtureAgent(name, comps, prob.features)
        for i in range(10):
            agent.observe(i, truth[i])
        mean, _ = agent.predict()
        errors[name] = float(np.abs(mean[10:] - truth[10:]).mean())
    assert errors["proposed_hybrid"] < 0.5 * errors["proposed_sub"]
