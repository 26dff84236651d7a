"""Agents: the mixture predictive (seed eq. 25), cluster weights (eqs. 26-28), fallbacks."""

from __future__ import annotations

import numpy as np
import pytest

from clusterte.adapt import Agent
from clusterte.adapt.agents import Component, MixtureAgent, kernels_from, proposed_components
from clusterte.adapt.episode import episode_summary, sample_targets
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


def test_episode_summary_charges_missed_targets_the_budget():
    import pandas as pd

    steps = pd.DataFrame(
        {
            "target_index": [0, 0, 1, 1, 1],
            "step": range(5),
            "reached": [False, True, False, False, False],
            "collision": [False] * 4 + [True],
            "distance_before": [1.0] * 5,
            "distance_after": [0.8] * 5,
        }
    )
    s = episode_summary(steps, n_targets=3, max_actions=3)
    assert s["actions_per_target"] == pytest.approx((2 + 3 + 3) / 3)
    assert s["success_rate"] == pytest.approx(1 / 3) and s["collisions"] == 1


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
