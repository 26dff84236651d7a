"""Agents: the mixture predictive (seed eq. 25), cluster weights (eqs. 26-28), fallbacks."""

from __future__ import annotations

import numpy as np
import pytest

from clusterte.adapt import Agent
from clusterte.adapt.agents import Component, MixtureAgent, kernels_from, proposed_components
from clusterte.adapt.episode import sample_targets
from clusterte.adapt.mcts import Arena
from clusterte.gp import GaussianProcess

K = 60


@pytest.fixture()
def setup():
    rng = np.random.default_rng(0)
    X = rng.uniform(-0.5, 0.5, (K, 2))
    truth_a = np.stack([X[:, 0], X[:, 1], 0.3 * X[:, 0]], 1)
    truth_b = truth_a + np.array([-0.2, 0.1, 0.5])
    kernels = kernels_from("matern52", 0.2, 2, (0.01, 0.01, 0.1), (1e-4, 1e-4, 1e-3))
    return X, truth_a, truth_b, kernels


def test_mixture_predictive_matches_formula(setup):
    X, a, b, kernels = setup
    agent = MixtureAgent(
        "m", [Component(a, kernels, np.log(0.7)), Component(b, kernels, np.log(0.3))], X
    )
    for i in (3, 10, 22):
        agent.observe(i, a[i] + 0.01)
    # Direct formula: per-component GP posteriors, weights ∝ p(D|c) π_c, then moments.
    logs, means, vars_ = [], [], []
    for prior, pi in ((a, 0.7), (b, 0.3)):
        m, v, lp = np.zeros((K, 3)), np.zeros((K, 3)), np.log(pi)
        for d in range(3):
            gp = GaussianProcess(kernels[d], X, prior[:, d])
            for i in (3, 10, 22):
                gp.observe(i, a[i, d] + 0.01)
            m[:, d], v[:, d] = gp.predict()
            v[:, d] += kernels[d].noise_var
            lp += gp.log_marginal()
        logs.append(lp)
        means.append(m)
        vars_.append(v)
    w = np.exp(np.array(logs) - max(logs))
    w /= w.sum()
    mean = w[0] * means[0] + w[1] * means[1]
    var = w[0] * (vars_[0] + means[0] ** 2) + w[1] * (vars_[1] + means[1] ** 2) - mean**2
    got_m, got_v = agent.predict()
    np.testing.assert_allclose(agent.weights(), w, rtol=1e-10)
    np.testing.assert_allclose(got_m, mean, atol=1e-10)
    np.testing.assert_allclose(got_v, var, atol=1e-10)


def test_weights_identify_the_right_component(setup):
    X, a, b, kernels = setup
    agent = MixtureAgent(
        "m", [Component(a, kernels, np.log(0.9)), Component(b, kernels, np.log(0.1))], X
    )
    np.testing.assert_allclose(agent.weights(), [0.9, 0.1])  # no data: the prior N_c / N
    for i in range(5):
        agent.observe(i, b[i])
    assert agent.weights()[1] > 0.99


def test_argmax_selection_uses_one_prior(setup):
    X, a, b, kernels = setup
    agent = MixtureAgent(
        "aprol", [Component(a, kernels), Component(b, kernels)], X, select="argmax"
    )
    agent.observe(0, b[0])
    agent.observe(1, b[1])
    np.testing.assert_array_equal(agent.weights(), [0.0, 1.0])
    np.testing.assert_allclose(agent.predict()[0][5], b[5], atol=0.05)


def test_proposed_falls_back_to_intact_prior(setup):
    X, a, b, kernels = setup
    comps = proposed_components(
        np.stack([b]), [kernels], np.array([1.0]), a, kernels, intact_weight=0.05
    )
    assert len(comps) == 2 and np.isclose(np.exp(comps[1].log_weight), 0.05)
    agent = MixtureAgent("proposed", comps, X)
    for i in range(6):
        agent.observe(i, a[i])  # the robot is intact: no cluster explains it
    assert agent.weights()[-1] > 0.95


def test_invalid_outcomes_are_not_learned(setup):
    X, a, _, kernels = setup
    agent = MixtureAgent("rte", [Component(a, kernels)], X)
    agent.observe(0, np.array([np.nan, 0.0, 0.0]))
    assert agent.n_obs == 0


def test_no_adapt_never_learns(setup):
    X, a, b, kernels = setup
    agent = MixtureAgent("no_adapt", [Component(a, kernels)], X, learn=False)
    agent.observe(0, b[0])
    np.testing.assert_array_equal(agent.predict()[0], a)


def test_agents_implement_the_agent_protocol(setup):
    X, a, b, kernels = setup
    agent = MixtureAgent("rte", [Component(a, kernels)], X)
    assert isinstance(agent, Agent) and agent.name == "rte"
    assert not isinstance(object(), Agent)

    class Constant:  # any object with the members is an agent (structural typing)
        name = "constant"

        def predict(self):
            return a, np.ones_like(a)

        def observe(self, policy_id, outcome):
            pass

    assert isinstance(Constant(), Agent)


def test_targets_respect_arena_and_spacing():
    arena = Arena(-1.0, 1.0, -1.0, 1.0, obstacles=((0.5, 0.5, 0.2, 0.2),))
    t = sample_targets(arena, 20, 0.5, np.random.default_rng(1))
    assert np.all(np.abs(t) < 1.0) and not arena.collides(t).any()
    assert np.all(np.linalg.norm(np.diff(t, axis=0), axis=1) >= 0.5)


def test_robot_metrics_charge_missed_targets_the_budget():
    import pandas as pd

    from clusterte.report import robot_metrics

    steps = pd.DataFrame(
        {
            "robot_id": "robot-0",
            "target_index": [0, 0, 1, 1, 1],
            "step": range(5),
            "reached": [False, True, False, False, False],
            "collision": [False] * 4 + [True],
            "distance_before": [1.0] * 5,
            "distance_after": [0.8] * 5,
            **{c: [0.0] * 5 for c in ("pred_dx", "pred_dy", "dx", "dy")},
            "valid": True,
        }
    )
    (s,) = robot_metrics(steps, n_targets=3, max_actions=3).to_dict("records")
    assert s["actions_per_target"] == pytest.approx((2 + 3 + 3) / 3)
    assert s["success_rate"] == pytest.approx(1 / 3) and s["collisions"] == 1
    assert s["n_actions"] == 5 and s["progress_per_action"] == pytest.approx(0.2)


def test_a_robot_thrown_out_of_the_arena_is_put_back_inside(setup, fake_world):
    """Regression: flipped robots were reset where they lay, sometimes outside the walls."""
    from clusterte.adapt.episode import ArenaTask, run_episode
    from clusterte.adapt.mcts import MCTSConfig

    X, a, _, kernels = setup
    # Every action throws the robot 2 m (out of the arena) and flips it.
    world = fake_world(lambda params: (2.0, True), collision=True)
    arena = Arena(-1.0, 1.0, -1.0, 1.0)
    task = ArenaTask(arena, np.array([[0.5, 0.5]]), max_actions_per_target=4)
    agent = MixtureAgent("rte", [Component(a, kernels)], X)
    steps = run_episode(
        world,
        np.zeros((K, 36)),
        agent,
        task,
        MCTSConfig(iterations=10, max_depth=2),
        np.random.default_rng(0),
    )
    assert steps["collision"].all()
    assert arena.inside(steps[["end_x", "end_y"]].to_numpy(), margin=arena.robot_radius).all()


def test_fleet_experiences_weights_each_robot_by_how_well_it_explains_the_new_one(setup):
    """fleet_experiences (issue #22): one component per fleet experience, its cluster's prior
    conditioned on that robot's observations; the new robot's data pick the right robot."""
    from clusterte.adapt.agents import experience_components
    from clusterte.priors import Experience, PooledData, Subcluster

    X, a, b, kernels = setup
    shift = np.zeros((K, 3))
    shift[:20] += 0.3  # robot 1 saw a local shift that the cluster mean does not have
    robots = [
        Experience("r0", np.arange(20), a[:20]),
        Experience("r1", np.arange(20), (a + shift)[:20]),
    ]
    subs = [
        Subcluster(0, (e.id,), (e.id,), PooledData.from_experiences([e]), 1 / 3) for e in robots
    ]
    comps = experience_components(a[None], [kernels], subs, b, kernels, 0.05)
    assert [c.label for c in comps] == ["exp0", "exp1", "intact"]
    np.testing.assert_allclose(np.exp([c.log_weight for c in comps]), [0.475, 0.475, 0.05])
    agent = MixtureAgent("fleet_experiences", comps, X)
    for i in (2, 7, 11):
        agent.observe(i, (a + shift)[i])
    w = agent.weights()
    assert w[1] > 0.95
    # The second robot's posterior predicts the unobserved policy it saw, the prior does not.
    mean, _ = agent.predict()
    assert abs(mean[15, 0] - (a + shift)[15, 0]) < 0.05 < abs(a[15, 0] - (a + shift)[15, 0])
    with pytest.raises(ValueError, match="at least one"):
        experience_components(a[None], [kernels], [], b, kernels, 0.05)


def _context(prob):
    """An adaptation context on a synthetic problem (SVD features, fixed kernels)."""
    from clusterte.adapt.context import AdaptationContext

    return AdaptationContext(
        params=np.zeros((prob.intact.shape[0], 36)),
        intact=prob.intact,
        sim_outcomes=prob.sim_outcomes,
        vectors=prob.vectors,
        rte_kernel={"kind": "se", "lengthscale": 0.1, "signal_var": 0.01, "noise_var": 1e-3},
        cluster_kernel={
            "kind": "matern52",
            "lengthscale": 1.0,
            "signal_var": 0.01,
            "noise_var": 1e-3,
        },
        features_kind="svd",
    )


def test_attribution_agents_from_the_context():
    """proposed_select is proposed with hard selection; rte_fleet is rte with the fleet's
    kernels; the model baselines refuse to run without their model."""
    from clusterte.adapt.context import FleetKernels
    from clusterte.dp import DPConfig, gibbs_cluster, synthetic_problem

    prob = synthetic_problem(n_policies=40, n_clusters=2, per_cluster=4, seed=1)
    ctx = _context(prob)
    model, _ = gibbs_cluster(
        prob.experiences,
        ctx.features(),
        prob.intact,
        prob.vectors,
        prob.sim_outcomes,
        DPConfig(sweeps=2, burn_in=0),
    )
    select = ctx.make_agent("proposed_select", model)
    mixture = ctx.make_agent("proposed", model)
    assert select.select == "argmax" and mixture.select == "mixture"
    assert [c.label for c in select.components] == [c.label for c in mixture.components]
    learned = kernels_from("se", 0.3, 2, 0.02, 4e-3)
    fk = FleetKernels(learned, kernels_from("matern52", 2.0, ctx.features().shape[1], 0.02, 4e-3))
    rte_fleet = ctx.make_agent("rte_fleet", fleet_kernels=fk)
    assert rte_fleet.components[0].kernels == learned
    np.testing.assert_array_equal(rte_fleet.components[0].mean, ctx.intact)
    sim = ctx.make_agent("sim_mixture_fleet", fleet_kernels=fk)
    assert len(sim.components) == 1 + len(prob.sim_outcomes)
    assert all(c.kernels == fk.sim for c in sim.components)
    for method in ("rte_fleet", "sim_mixture_fleet"):
        with pytest.raises(ValueError, match="kernels learned from the fleet"):
            ctx.make_agent(method)
    for method in ("fleet_pooled", "proposed_truth", "fleet_experiences"):
        with pytest.raises(ValueError, match="needs its fleet model"):
            ctx.make_agent(method)


def test_fleet_kernels_round_trip(tmp_path):
    from clusterte.adapt.context import FleetKernels

    fk = FleetKernels(
        kernels_from("se", 0.3, 2, 0.02, 4e-3), kernels_from("matern52", 2.0, 5, 0.01, 1e-3)
    )
    assert FleetKernels.load(fk.save(tmp_path / "k" / "fleet_kernels.json")) == fk


def test_every_measured_noise_includes_the_odometry_variance(tmp_path):
    """The simulated chains measure noise with exact odometry; the deployed robot's sensor adds
    its variance to every fixed-kernel prior (rte, the simulated priors, the oracle and the
    intact component), and the context keeps it through save and load."""
    from clusterte.adapt.context import AdaptationContext, OraclePrior

    K, M = 12, 2
    rng = np.random.default_rng(0)
    kernel = {"kind": "se", "lengthscale": 0.3, "signal_var": 0.01, "noise_var": 5e-3}
    intact_noise, sim_noise = np.array([1e-3, 2e-3, 3e-3]), np.full((M, 3), 4e-3)
    sds = (0.01, 0.02, 0.05)
    ctx = AdaptationContext(
        params=np.zeros((K, 36)),
        intact=rng.normal(size=(K, 3)),
        sim_outcomes=rng.normal(size=(M, K, 3)),
        vectors=np.linalg.qr(rng.normal(size=(K, 3)))[0].T[None].repeat(3, 0),
        rte_kernel=kernel,
        cluster_kernel=kernel,
        intact_noise=intact_noise,
        sim_noise=sim_noise,
        odometry_noise=sds,
    )
    odo = np.square(sds)

    def noise(agent, c=0):
        return np.array([k.noise_var for k in agent.components[c].kernels])

    np.testing.assert_allclose(noise(ctx.make_agent("rte")), intact_noise + odo)
    sim = ctx.make_agent("sim_mixture")
    np.testing.assert_allclose(noise(sim, 0), intact_noise + odo)
    np.testing.assert_allclose(noise(sim, 1), sim_noise[0] + odo)
    oracle = OraclePrior(ctx.intact, np.array([6e-3, 6e-3, 6e-3]))
    np.testing.assert_allclose(noise(ctx.make_agent("oracle", oracle=oracle)), 6e-3 + odo)
    np.testing.assert_allclose(noise(ctx.make_agent("proposed")), intact_noise + odo)
    ctx.save(tmp_path / "context.npz")
    loaded = AdaptationContext.load(tmp_path / "context.npz")
    assert loaded.odometry_noise == sds
    np.testing.assert_allclose(noise(loaded.make_agent("rte")), intact_noise + odo)
    exact = AdaptationContext(**{**ctx.__dict__, "odometry_noise": (0.0, 0.0, 0.0)})
    np.testing.assert_allclose(noise(exact.make_agent("rte")), intact_noise)


def test_probe_error_scores_the_prediction_after_n_actions_and_changes_nothing_else(
    setup, fake_world
):
    """The probe set scores, at steps 0, 5, 10 and 20, the model the agent had after that many
    actions (replayed here from the episode's own observations) on fixed policies, and the
    episode is otherwise bit for bit the one without a probe."""
    from clusterte.adapt.episode import PROBE_AFTER, ArenaTask, ProbeSet, run_episode
    from clusterte.adapt.mcts import MCTSConfig

    X, a, b, kernels = setup
    arena = Arena(-3.0, 3.0, -3.0, 3.0)
    # The robot creeps 2 cm per action towards a target 2.5 m away: 24 actions, none reached.
    task = ArenaTask(arena, np.array([[2.5, 0.0]]), max_actions_per_target=24)
    probe = ProbeSet(np.array([3, 17, 40]), b[[3, 17, 40]])

    def episode(with_probe):
        return run_episode(
            fake_world(lambda params: (0.02, False)),
            np.zeros((K, 36)),
            MixtureAgent("rte", [Component(a, kernels)], X),
            task,
            MCTSConfig(iterations=10, max_depth=2),
            np.random.default_rng(0),
            probe=probe if with_probe else None,
        )

    steps, plain = episode(True), episode(False)
    assert len(steps) == 24
    assert "probe_error" not in plain
    assert steps.drop(columns=["probe_error", "plan_seconds"]).equals(
        plain.drop(columns=["plan_seconds"])
    )
    scored = steps.loc[np.isfinite(steps["probe_error"]), "step"].tolist()
    assert scored == list(PROBE_AFTER)
    for n in PROBE_AFTER:
        replay = MixtureAgent("rte", [Component(a, kernels)], X)
        for row in steps.head(n).itertuples():
            replay.observe(row.policy_id, np.array([row.dx, row.dy, row.dyaw]))
        mean, _ = replay.predict()
        err = np.hypot(*(mean[[3, 17, 40], :2] - b[[3, 17, 40], :2]).T).mean()
        assert steps.loc[steps["step"] == n, "probe_error"].item() == pytest.approx(err)


def test_hybrid_without_a_fleet_model_is_the_simulated_mixture():
    from clusterte.dp import synthetic_problem

    prob = synthetic_problem(n_policies=30, n_clusters=2, per_cluster=2, seed=3)
    ctx = _context(prob)
    hybrid, sim = ctx.make_agent("proposed_hybrid"), ctx.make_agent("sim_mixture")
    assert [c.label for c in hybrid.components] == [f"sim:{c.label}" for c in sim.components]
    for h, s in zip(hybrid.components, sim.components, strict=True):
        np.testing.assert_array_equal(h.mean, s.mean)
        assert h.kernels == s.kernels
    np.testing.assert_allclose(hybrid.weights(), sim.weights())
