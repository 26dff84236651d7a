"""Flips as data, measured reset-free noise, the oracles' priors, planner replicates."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from clusterte.adapt.agents import Component, MixtureAgent, condition_components, kernels_from
from clusterte.adapt.context import AdaptationContext, OraclePrior
from clusterte.adapt.episode import ArenaTask, run_episode
from clusterte.adapt.mcts import Arena, MCTSConfig
from clusterte.cases import CaseSetup, case_jobs, case_test_set, sample_test_cases
from clusterte.fleet import TaskSettings
from clusterte.seeding import chain_seeds, episode_rng
from clusterte.sim.conditions import ConditionDistribution, ConditionSpec
from clusterte.sim.reset_free import (
    NOISE_FLOOR,
    ResetFreeOutcomes,
    measure_chain,
    noise_policies,
    run_chain,
)
from clusterte.sim.world import SimSettings
from tasks.conditions import read_reset_free, reset_free_frame

K = 12


def kernels(noise=(1e-4, 1e-4, 1e-3)):
    return kernels_from("matern52", 0.3, 2, (0.01, 0.01, 0.1), noise)


def context(**kw) -> AdaptationContext:
    rng = np.random.default_rng(0)
    intact = rng.normal(0, 0.2, (K, 3))
    sim = intact[None] + rng.normal(0, 0.05, (2, K, 3))
    cfg = {
        "kind": "matern52",
        "lengthscale": 0.3,
        "signal_var": [0.01] * 3,
        "noise_var": [1e-4] * 3,
    }
    return AdaptationContext(
        params=rng.normal(size=(K, 36)),
        intact=intact,
        sim_outcomes=sim,
        vectors=rng.normal(size=(3, 2, K)) / np.sqrt(K),
        rte_kernel={**cfg, "kind": "se"},
        cluster_kernel=cfg,
        features_kind="svd",
        **kw,
    )


# ---------------------------------------------------------------------------------------------
# Reset-free outcomes: mean and spread
# ---------------------------------------------------------------------------------------------


def test_noise_var_is_the_mean_per_policy_sample_variance():
    rng = np.random.default_rng(1)
    y = rng.normal(0, [0.02, 0.03, 0.1], (4, 6, 3))
    rf = ResetFreeOutcomes(np.arange(6), y, np.zeros((4, 6), bool))
    expected = np.var(y, axis=0, ddof=1).mean(axis=0)
    expected[2] = np.mean(
        [np.var(np.angle(np.exp(1j * (y[:, j, 2] - rf.mean()[j, 2]))), ddof=1) for j in range(6)]
    )
    np.testing.assert_allclose(rf.noise_var(), expected, rtol=1e-12)
    np.testing.assert_allclose(rf.mean()[:, :2], y[..., :2].mean(0))


def test_dyaw_spread_and_mean_wrap_around_pi():
    y = np.zeros((2, 1, 3))
    y[:, 0, 2] = [np.pi - 0.05, -np.pi + 0.05]  # 0.1 rad apart across the wrap
    rf = ResetFreeOutcomes(np.arange(1), y, np.zeros((2, 1), bool))
    assert abs(abs(rf.mean()[0, 2]) - np.pi) < 1e-9
    assert rf.noise_var()[2] == pytest.approx(np.var([-0.05, 0.05], ddof=1))


def test_spread_skips_nonfinite_samples_and_has_a_floor():
    y = np.zeros((3, 2, 3))
    y[0, 0] = np.nan
    rf = ResetFreeOutcomes(np.arange(2), y, np.zeros((3, 2), bool))
    np.testing.assert_array_equal(rf.noise_var(), NOISE_FLOOR)
    np.testing.assert_array_equal(rf.mean(), 0.0)
    with pytest.raises(ValueError, match="at least 2 chains"):
        ResetFreeOutcomes(np.arange(2), y[:1], np.zeros((1, 2), bool)).noise_var()


def test_reset_free_table_round_trips(tmp_path):
    rng = np.random.default_rng(2)
    rf = ResetFreeOutcomes(
        np.array([3, 5, 9]), rng.normal(size=(2, 3, 3)), rng.random((2, 3)) > 0.5
    )
    reset_free_frame(rf).sample(frac=1.0, random_state=0).to_parquet(tmp_path / "rf.parquet")
    back = read_reset_free(tmp_path / "rf.parquet")
    np.testing.assert_array_equal(back.policy_ids, rf.policy_ids)
    np.testing.assert_array_equal(back.outcomes, rf.outcomes)
    np.testing.assert_array_equal(back.flipped, rf.flipped)


def test_noise_policies_and_chain_seeds_are_seeded():
    a = noise_policies(50, 8, np.random.default_rng(0))
    assert len(set(a)) == 8 and np.all(np.diff(a) > 0)
    np.testing.assert_array_equal(a, noise_policies(50, 8, np.random.default_rng(0)))
    assert len(noise_policies(5, 8, np.random.default_rng(0))) == 5
    assert chain_seeds(0, 3) == chain_seeds(0, 3) != chain_seeds(1, 3)
    assert chain_seeds(0, 3)[:2] == chain_seeds(0, 2)


def line_world(fake_world):
    """Policy k moves the robot k cm forward; policy 0 flips it."""
    return fake_world(lambda params: (0.01 * int(params[0]), int(params[0]) == 0))


def test_a_chain_runs_back_to_back_from_one_reset(fake_world):
    world = line_world(fake_world)
    params = np.arange(K, dtype=float)[:, None] * np.ones((1, 36))
    out, flipped = run_chain(world, params, np.array([3, 0, 5]), warmup=2)
    np.testing.assert_allclose(out[:, 0], [0.03, 0.0, 0.05])
    np.testing.assert_array_equal(flipped, [False, True, False])
    # One reset at the start, one after the flip (where it lay: after warm-up 2 and policy 3).
    assert world.resets == [(0.0, 0.0, 0.0), (pytest.approx(0.05), 0.0, 0.0)]


@pytest.mark.slow
def test_measure_chain_returns_outcomes_in_policy_order():
    settings = SimSettings(
        timestep=0.01, solver_iterations=10, policy_duration=0.5, settle_duration=0.2
    )
    params = np.random.default_rng(0).uniform(0, 1, (4, 36))
    spec = ConditionSpec().model_dump_json()
    out, flipped = measure_chain(spec, settings, params, np.array([2, 0, 3]), seed=5)
    again, _ = measure_chain(spec, settings, params, np.array([2, 0, 3]), seed=5)
    assert out.shape == (3, 3) and flipped.shape == (3,)
    np.testing.assert_array_equal(out, again)  # deterministic given the seed


# ---------------------------------------------------------------------------------------------
# Flips as data
# ---------------------------------------------------------------------------------------------


def test_tables_fill_only_nonfinite_entries_with_a_zero_move():
    y = np.array([[[0.2, 0.1, 0.3], [np.nan, np.nan, np.nan]]])
    np.testing.assert_array_equal(AdaptationContext.filled(y), [[[0.2, 0.1, 0.3], [0, 0, 0]]])


def test_the_agent_learns_from_a_flipped_action(fake_world):
    rng = np.random.default_rng(0)
    X = rng.uniform(-0.5, 0.5, (K, 2))
    prior = np.tile([0.3, 0.0, 0.0], (K, 1))  # every policy looks like a good forward move
    agent = MixtureAgent("rte", [Component(prior, kernels())], X)
    world = line_world(fake_world)
    params = np.zeros((K, 36))  # every policy is "policy 0": it flips and goes nowhere
    task = ArenaTask(Arena(-1.0, 1.0, -1.0, 1.0), np.array([[0.8, 0.0]]), 3)
    steps = run_episode(
        world, params, agent, task, MCTSConfig(iterations=20, max_depth=2), np.random.default_rng(0)
    )
    assert steps["flipped"].all() and agent.n_obs == len(steps)
    mean, _ = agent.predict()
    assert mean[steps["policy_id"].iloc[0], 0] < 0.05  # learned: this policy goes nowhere
    assert "pred_sd_dyaw" in steps and (steps["pred_sd_dyaw"] > 0).all()


# ---------------------------------------------------------------------------------------------
# Measured noise in the priors; the oracles
# ---------------------------------------------------------------------------------------------


def test_every_prior_takes_its_conditions_measured_noise(tmp_path):
    intact_noise = np.array([4e-4, 5e-4, 3e-3])
    sim_noise = np.array([[1e-3, 2e-3, 1e-2], [3e-3, 4e-3, 2e-2]])
    ctx = context(intact_noise=intact_noise, sim_noise=sim_noise)
    ctx.save(tmp_path / "ctx.npz")
    ctx = AdaptationContext.load(tmp_path / "ctx.npz")
    rte = ctx.make_agent("rte")
    np.testing.assert_array_equal(rte.noise[0], intact_noise)
    mix = ctx.make_agent("sim_mixture")
    np.testing.assert_array_equal(mix.noise, np.vstack([intact_noise, sim_noise]))
    assert ctx.make_agent("proposed").noise[-1].tolist() == intact_noise.tolist()
    # Without a measurement: the configured noise.
    np.testing.assert_array_equal(context().make_agent("rte").noise[0], [1e-4] * 3)


def test_oracles_use_the_proposed_inputs_and_kernel_with_their_own_prior_and_noise(tmp_path):
    ctx = context(intact_noise=np.full(3, 1e-3), sim_noise=np.full((2, 3), 1e-3))
    truth = ctx.sim_outcomes[1].copy()
    truth[4] = np.nan
    path = OraclePrior(truth, np.array([2e-3, 3e-3, 4e-2])).save(tmp_path / "o.npz")
    prior = OraclePrior.load(path)
    for method in ("oracle", "oracle_rf"):
        agent = ctx.make_agent(method, oracle=prior)
        proposed = ctx.make_agent("proposed")
        assert agent.gps[0][0].X_all.shape == (K, 6)  # the SVD loadings, not the descriptor
        np.testing.assert_array_equal(agent.gps[0][0].X_all, proposed.gps[0][0].X_all)
        assert agent.components[0].kernels[0].kind == proposed.components[0].kernels[0].kind
        np.testing.assert_array_equal(agent.noise[0], [2e-3, 3e-3, 4e-2])
        mean, _ = agent.predict()
        np.testing.assert_allclose(mean[4], 0.0)  # non-finite entry: a zero move
        np.testing.assert_allclose(np.delete(mean, 4, 0), np.delete(truth, 4, 0))
    with pytest.raises(ValueError, match="oracle_rf needs"):
        ctx.make_agent("oracle_rf")


def test_condition_components_take_one_kernel_triple_per_component():
    intact, sim = np.zeros((K, 3)), np.ones((2, K, 3))
    ks = [kernels((n, n, n)) for n in (1e-4, 2e-4, 3e-4)]
    comps = condition_components(intact, sim, ks)
    assert [c.kernels[0].noise_var for c in comps] == [1e-4, 2e-4, 3e-4]
    assert len(condition_components(intact, sim, kernels())) == 3
    with pytest.raises(ValueError, match="kernel triples"):
        condition_components(intact, sim, ks[:2])


# ---------------------------------------------------------------------------------------------
# Test cases: slopes apart, planner replicates with common random numbers
# ---------------------------------------------------------------------------------------------


def test_slope_cases_form_their_own_test_set():
    assert case_test_set("seen", ConditionSpec(slope_deg=10.0)) == "seen_slope"
    assert case_test_set("novel", ConditionSpec(friction=0.2)) == "novel"
    world = ConditionDistribution.model_validate(
        {"conditions": [{"spec": {"name": "flat"}}, {"spec": {"name": "slope", "slope_deg": 8}}]}
    )
    cases = sample_test_cases(world, [], 30, 1, 0)
    slope = cases["condition"] == "slope"
    assert slope.any() and (cases.loc[slope, "test_set"] == "seen_slope").all()
    assert (cases.loc[~slope, "test_set"] == "seen").all()


def test_replicates_share_condition_and_targets_but_not_the_planner():
    case = SimpleNamespace(
        case="seen-000",
        test_set="seen",
        condition="ice",
        spec=ConditionSpec(friction=0.2).model_dump_json(),
        seed=7,
    )
    task = TaskSettings((-1, 1, -1, 1), (), 0.25, 2, 3, 0.3)
    setup = CaseSetup(["rte", "oracle"], "ctx.npz", SimSettings(), task, {}, planner_seeds=3)
    jobs = case_jobs(case, setup, {"oracle": "o.npz"})
    runs = [j for j in jobs if dict(j.tags)["test_set"] == "seen"]
    assert len(runs) == 6 and len(jobs) == 7  # 2 methods x 3 replicates + the reference
    assert {j.replicate for j in runs} == {0, 1, 2}
    assert len({j.experience_id for j in jobs}) == len(jobs)
    assert {j.seed for j in jobs} == {7} and {j.spec_json for j in runs} == {case.spec}
    assert [j.oracle_path for j in runs if j.method == "oracle"] == ["o.npz"] * 3
    draws = [episode_rng(7, r).random() for r in range(3)]
    assert len(set(draws)) == 3 and draws[0] == np.random.default_rng([7, 11]).random()
    with pytest.raises(ValueError, match="no oracle prior given for oracle"):
        case_jobs(case, CaseSetup(["oracle"], "ctx.npz", SimSettings(), task, {}), {})


def test_attribution_baselines_get_their_own_fleet_priors():
    case = SimpleNamespace(
        case="seen-000",
        test_set="seen",
        condition="ice",
        spec=ConditionSpec().model_dump_json(),
        seed=7,
    )
    task = TaskSettings((-1, 1, -1, 1), (), 0.25, 2, 3, 0.3)
    methods = ["rte", "rte_fleet", "fleet_pooled", "proposed", "proposed_select"]
    paths = {"rte_fleet": "k/fleet_kernels.json", "fleet_pooled": "b/fleet_pooled"}
    setup = CaseSetup(
        methods, "ctx.npz", SimSettings(), task, {}, {1.0: "m/v0001"}, baseline_paths=paths
    )
    jobs = case_jobs(case, setup, {})
    model_of = {j.method: j.model_dir for j in jobs if dict(j.tags)["test_set"] == "seen"}
    assert model_of == {
        "rte": None,
        "rte_fleet": "k/fleet_kernels.json",
        "fleet_pooled": "b/fleet_pooled",
        "proposed": "m/v0001",
        "proposed_select": "m/v0001",
    }
    with pytest.raises(ValueError, match="no fleet-learned prior given for fleet_pooled"):
        CaseSetup(["fleet_pooled"], "ctx.npz", SimSettings(), task, {})
