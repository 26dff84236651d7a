"""The fleet mixture's calibration (issue #30): between-robot variance, tempered evidence,
leave-one-experience-out replay."""

from __future__ import annotations

import numpy as np
import pytest

from clusterte.adapt.agents import (
    Component,
    MixtureAgent,
    kernels_from,
    subcluster_components,
)
from clusterte.adapt.calibration import (
    MixtureCalibration,
    between_robot_variance,
    calibrate,
    model_without,
    replay_log_scores,
)
from clusterte.priors import ClusterModel, ClusterPrior, Experience, PooledData, Subcluster

K = 24
NOISE = (0.01, 0.02, 0.03)


def _model(groups: dict[int, list[list[Experience]]], offsets) -> ClusterModel:
    """Rank-1 clusters with a null basis (prior mean = intact + an offset per dim), one per key of ``groups``,
    each with the given sub-clusters of experiences."""
    n = sum(len(s) for subs in groups.values() for s in subs)
    clusters, subclusters = [], []
    for c, subs in groups.items():
        members = tuple(e.id for s in subs for e in s)
        kernels = kernels_from("matern52", 0.5, 2, 0.1, NOISE)
        alpha = np.column_stack([np.zeros(3), np.asarray(offsets[c], float)])
        clusters.append(ClusterPrior(alpha, kernels, len(members) / n, members))
        for s in subs:
            subclusters.append(
                Subcluster(
                    c,
                    tuple(e.id for e in s),
                    tuple(e.id for e in s),
                    PooledData.from_experiences(s),
                    len(s) / (len(members) + 1.0),
                )
            )
    ids = [e.id for subs in groups.values() for s in subs for e in s]
    return ClusterModel(
        clusters, 1, experience_ids=ids, dp_alpha=1.0, subclusters=subclusters,
        subcluster_alpha=1.0,
    )  # fmt: skip


def _robots(rng, name, f, n_robots, tau, steps=K):
    out = []
    for r in range(n_robots):
        own = f + tau * rng.normal(size=f.shape)  # a robot's own function around the shared one
        p = rng.permutation(K)[:steps]
        y = own[p] + np.sqrt(NOISE) * rng.normal(size=(steps, 3))
        out.append(Experience(f"{name}-{r:02d}", p, y))
    return out


def test_between_robot_variance_recovers_a_known_spread():
    rng = np.random.default_rng(0)
    f = rng.normal(size=(K, 3))
    tau = np.array([0.2, 0.1, 0.3])
    exps = _robots(rng, "a", f, 40, tau)
    model = _model({0: [exps]}, [[0, 0, 0]])
    tau2, pairs = between_robot_variance(model, exps)
    assert pairs == K
    np.testing.assert_allclose(tau2, tau**2, rtol=0.3)
    # robots that share one function: no spread beyond the noise
    same = _robots(rng, "b", f, 40, np.zeros(3))
    tau2_same, _ = between_robot_variance(_model({0: [same]}, [[0, 0, 0]]), same)
    assert np.all(tau2_same < 0.2 * tau**2)


def test_pooled_noise_adds_the_between_robot_variance():
    pooled = PooledData(np.array([0, 1]), np.zeros((2, 3)), np.array([1, 4]))
    np.testing.assert_allclose(
        pooled.noise_var(np.array(NOISE), np.array([1.0, 2.0, 3.0])),
        np.array(NOISE)[None] / np.array([[1], [4]]) + np.array([[1.0, 2.0, 3.0]]),
    )


def test_model_without_follows_the_counts_and_empties_a_lone_situation():
    rng = np.random.default_rng(1)
    f = rng.normal(size=(K, 3))
    a, b = _robots(rng, "a", f, 3, np.zeros(3)), _robots(rng, "b", f + 1, 1, np.zeros(3))
    model = _model({0: [a], 1: [b]}, [[0, 0, 0], [1, 1, 1]])
    exps = a + b
    less = model_without(model, a[0].id, exps)
    assert [c.members for c in less.clusters] == [(a[1].id, a[2].id), (b[0].id,)]
    np.testing.assert_allclose(less.weights, [2 / 3, 1 / 3])
    sub = less.subclusters[0]
    assert sub.members == (a[1].id, a[2].id) and sub.weight == pytest.approx(2 / 3)
    expected = PooledData.from_experiences(a[1:])
    np.testing.assert_array_equal(sub.pooled.policy_ids, expected.policy_ids)
    np.testing.assert_allclose(sub.pooled.mean, expected.mean)
    alone = model_without(model, b[0].id, exps)
    assert alone.n_clusters == 1 and len(alone.subclusters) == 1
    assert all(s.cluster == 0 for s in alone.subclusters)


def _components(intact):
    def build(model: ClusterModel, tau_scale: float) -> list[Component]:
        means = model.prior_means(intact, np.zeros((3, 1, K)))
        return subcluster_components(
            means,
            [c.kernels for c in model.clusters],
            model.weights,
            model.subclusters,
            model.subcluster_alpha,
            intact,
            kernels_from("matern52", 0.5, 2, 0.1, NOISE),
            0.05,
            tau_scale,
        )

    return build


def test_tempered_weights_follow_the_evidence_to_a_power():
    rng = np.random.default_rng(2)
    feats = rng.uniform(size=(K, 2))
    intact = np.zeros((K, 3))
    exps = _robots(rng, "a", np.ones((K, 3)), 2, np.zeros(3))
    model = _model({0: exps and [exps]}, [[1, 1, 1]])
    comps = _components(intact)(model, 0.0)
    full, half = MixtureAgent("f", comps, feats), MixtureAgent("h", comps, feats, temper=0.5)
    for agent in (full, half):
        agent.observe(3, np.array([1.0, 1.0, 1.0]))
        agent.observe(5, np.array([0.9, 1.1, 1.0]))
    logw = half.log_prior + 0.5 * full.log_evidence()
    np.testing.assert_allclose(
        half.weights(), np.exp(logw - logw.max()) / np.exp(logw - logw.max()).sum()
    )
    assert half.weights().max() < full.weights().max()  # slower to commit
    with pytest.raises(ValueError, match="temper"):
        MixtureAgent("x", comps, feats, temper=0.0)


def test_replay_scores_what_the_agent_predicts_before_each_step():
    rng = np.random.default_rng(3)
    feats = rng.uniform(size=(K, 2))
    intact = np.zeros((K, 3))
    exps = _robots(rng, "a", np.ones((K, 3)), 3, np.zeros(3))
    model = _model({0: [exps]}, [[1, 1, 1]])
    comps = _components(intact)(model, 0.25)
    new = _robots(rng, "n", np.ones((K, 3)), 1, np.zeros(3), steps=6)[0]
    scores = replay_log_scores(MixtureAgent("r", comps, feats), new.policy_ids, new.outcomes, [1.0])
    twin = MixtureAgent("t", comps, feats)
    for t, (p, y) in enumerate(zip(new.policy_ids, new.outcomes, strict=True)):
        mean, var = twin.predict()
        direct = -0.5 * ((y - mean[p]) ** 2 / var[p] + np.log(2 * np.pi * var[p])).sum()
        assert scores[0, t] == pytest.approx(direct, rel=1e-9, abs=1e-9)
        twin.observe(int(p), y)


def test_calibrate_searches_the_grid_on_held_out_fleet_experiences():
    rng = np.random.default_rng(4)
    feats = rng.uniform(size=(K, 2))
    intact = np.zeros((K, 3))
    a = _robots(rng, "a", np.ones((K, 3)), 4, np.full(3, 0.3), steps=8)
    b = _robots(rng, "b", -np.ones((K, 3)), 4, np.full(3, 0.3), steps=8)
    model = _model({0: [a], 1: [b]}, [[1, 1, 1], [-1, -1, -1]])
    cal = calibrate(
        model, a + b, _components(intact), feats, tau_scales=(0.0, 4.0), tempers=(1.0, 0.5)
    )
    assert len(cal.table) == 4 and {r["n_experiences"] for r in cal.table} == {8}
    best = max(cal.table, key=lambda r: r["log_score"])
    assert (cal.tau_scale, cal.temper) == (best["tau_scale"], best["temper"])
    # robots that differ by much more than the noise: the pooled means must not be trusted as
    # one robot's
    assert cal.tau_scale == 4.0
    again = MixtureCalibration.from_json(cal.to_json())
    assert again.to_json() == cal.to_json()


def test_calibrated_methods_from_the_context(tmp_path):
    """proposed_cal: the DP's new-situation mass alpha / (N + alpha) on the simulated library,
    the model's temper and between-robot variance; proposed_temper keeps proposed_sub's
    fallback; both refuse an uncalibrated model; the calibration survives save and load."""
    from test_agents import _context

    from clusterte.dp import DPConfig, gibbs_cluster, synthetic_problem
    from clusterte.reclustering import add_subclusters

    prob = synthetic_problem(n_policies=40, n_clusters=2, per_cluster=4, seed=1)
    ctx = _context(prob)
    model, _ = gibbs_cluster(
        prob.experiences, ctx.features(), prob.intact, prob.vectors, prob.sim_outcomes,
        DPConfig(sweeps=2, burn_in=0),
    )  # fmt: skip
    from clusterte.config import ClusteringConfig

    clustering = ClusteringConfig.model_validate({"subclusters": {"enabled": True}})
    add_subclusters(model, prob.experiences, ctx, clustering, seed=0)
    for method in ("proposed_cal", "proposed_temper"):
        with pytest.raises(ValueError, match="calibrated model"):
            ctx.make_agent(method, model)
    cal = calibrate(model, prob.experiences, ctx.calibrated_components, ctx.features())
    model.calibration = cal.to_json()
    loaded = ClusterModel.load(model.save(tmp_path / "m"))
    assert loaded.calibration == model.calibration and loaded == model
    agent = ctx.make_agent("proposed_cal", loaded)
    assert agent.temper == cal.temper
    n, alpha = len(model.experience_ids), model.dp_alpha
    sim = [c for c in agent.components if c.label.startswith("sim:")]
    assert len(sim) == 1 + len(prob.sim_outcomes)
    prior = np.exp(agent.log_prior) / np.exp(agent.log_prior).sum()
    labels = [c.label for c in agent.components]
    assert prior[[lab.startswith("sim:") for lab in labels]].sum() == pytest.approx(
        alpha / (n + alpha)
    )
    temper = ctx.make_agent("proposed_temper", loaded)
    sub = ctx.make_agent("proposed_sub", loaded)
    assert [c.label for c in temper.components] == [c.label for c in sub.components]
    assert temper.temper == cal.temper and sub.temper == 1.0


def test_the_calibration_is_fitted_only_where_the_config_asks_for_it():
    """``clustering.subclusters.calibration`` off: the re-clustering fits the sub-clusters and
    leaves the calibration (a minute of replay on quick's fleet) out; on: both."""
    from test_agents import _context

    from clusterte.config import ClusteringConfig
    from clusterte.dp import DPConfig, gibbs_cluster, synthetic_problem
    from clusterte.reclustering import extend_model

    prob = synthetic_problem(n_policies=40, n_clusters=2, per_cluster=4, seed=1)
    ctx = _context(prob)
    fitted = {}
    for calibration in (False, True):
        model, _ = gibbs_cluster(
            prob.experiences, ctx.features(), prob.intact, prob.vectors, prob.sim_outcomes,
            DPConfig(sweeps=2, burn_in=0),
        )  # fmt: skip
        clustering = ClusteringConfig.model_validate({"subclusters": {"calibration": calibration}})
        fitted[calibration] = extend_model(model, prob.experiences, ctx, clustering, seed=0)
    assert fitted[False].calibration is None and fitted[True].calibration is not None
    assert fitted[False].subclusters and [s.members for s in fitted[False].subclusters] == [
        s.members for s in fitted[True].subclusters
    ]
