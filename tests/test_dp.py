"""Tests for clusterte.dp: concentration, CRP prior, Gibbs sampler behaviour."""

import math

import numpy as np
import pytest
from sklearn.metrics import adjusted_rand_score

from clusterte.dp import (
    DPConfig,
    concentration_from,
    gibbs_cluster,
    log_crp_prior,
    synthetic_problem,
)
from clusterte.gp import Kernel
from clusterte.priors import ClusterModel, Experience


def run(problem, exps=None, **kw):
    cfg_kw = {"sweeps": 6, "burn_in": 2, "seed": 0} | kw.pop("cfg", {})
    return gibbs_cluster(
        problem.experiences if exps is None else exps,
        problem.features,
        problem.intact,
        problem.vectors,
        problem.sim_outcomes,
        DPConfig(**cfg_kw),
        **kw,
    )


@pytest.fixture(scope="module")
def problem():
    # seed eq. 15 model: K = 300 policies, M = 12 simulated conditions (basis by SVD),
    # 4 hidden situations (not among the simulated ones), 15 experiences of 15-20 steps each
    return synthetic_problem(
        n_policies=300, n_sim=12, n_clusters=4, per_cluster=15, n_obs=(15, 20), seed=2
    )


@pytest.fixture(scope="module")
def fitted(problem):
    return run(problem)


def test_concentration_from_seed_values():
    a = concentration_from(0.005, 1000)
    assert a == pytest.approx(5.0, abs=0.03)
    assert a / (1000 - 1 + a) == pytest.approx(0.005, rel=1e-12)
    assert DPConfig().concentration == pytest.approx(a)
    assert DPConfig(alpha=2.0).concentration == 2.0
    for bad in [(0.0, 10), (1.0, 10), (0.1, 0.5)]:
        with pytest.raises(ValueError):
            concentration_from(*bad)


def test_log_crp_prior_matches_sequential_seating():
    alpha, labels = 1.7, [0, 0, 1, 0, 2, 1, 1]
    logp, counts = 0.0, {}
    for i, z in enumerate(labels):
        n_z = counts.get(z, 0)
        logp += math.log((n_z if n_z else alpha) / (i + alpha))
        counts[z] = n_z + 1
    assert log_crp_prior(np.array(list(counts.values())), alpha) == pytest.approx(logp)


def test_synthetic_recovery(problem, fitted):
    model, trace = fitted
    ari = adjusted_rand_score(problem.labels, model.assignment())
    assert ari >= 0.9, (ari, [r["n_clusters"] for r in trace])
    assert abs(model.n_clusters - 4) <= 1
    # cluster prior means recover the hidden situations' outcomes (noise sd 0.02)
    mus = model.prior_means(problem.intact, problem.vectors)
    for c, cl in enumerate(model.clusters):
        idx = [int(m[3:]) for m in cl.members]
        truth = np.bincount(problem.labels[idx]).argmax()
        rmse = np.sqrt(np.mean((mus[c] - problem.cluster_outcomes[truth]) ** 2))
        assert rmse < 0.02


def test_model_structure_trace_and_best_state(problem, fitted):
    model, trace = fitted
    assert len(trace) == 6 and [r["sweep"] for r in trace] == list(range(6))
    for key in ("log_prob", "log_prior", "log_lik", "n_clusters", "seconds", "changed"):
        assert all(key in r for r in trace)
    assert model.best_sweep >= 2  # burn-in excluded
    eligible = [r["log_prob"] for r in trace[2:]]
    assert trace[model.best_sweep]["log_prob"] == max(eligible)
    assert model.trace == trace
    assert all(len(c.members) > 0 for c in model.clusters)  # no empty clusters
    assert sum(len(c.members) for c in model.clusters) == len(problem.experiences)
    assert model.weights.sum() == pytest.approx(1.0)
    assert list(model.weights) == sorted(model.weights, reverse=True)
    assert model.experience_ids == [e.id for e in problem.experiences]
    assert model.dp_alpha == pytest.approx(concentration_from(0.005, 1000))
    assert model.rank == problem.vectors.shape[1]
    assert np.isfinite(trace[-1]["log_prob"])


def test_deterministic_with_seed(problem, fitted):
    model, trace = fitted
    model2, trace2 = run(problem)
    np.testing.assert_array_equal(model2.assignment(), model.assignment())
    assert [r["log_prob"] for r in trace2] == [r["log_prob"] for r in trace]
    np.testing.assert_array_equal(model2.alphas, model.alphas)
    assert [c.kernels for c in model2.clusters] == [c.kernels for c in model.clusters]


def test_save_load_fitted_model(fitted, tmp_path):
    model, _ = fitted
    model.save(tmp_path)
    assert ClusterModel.load(tmp_path) == model


def test_warm_start_keeps_assignments(problem, fitted):
    model, _ = fitted
    seen = []
    model2, trace2 = run(
        problem, init=model, progress=seen.append, cfg={"sweeps": 3, "burn_in": 0, "seed": 7}
    )
    assert len(seen) == 3 and seen[-1]["sweep"] == 2
    assert adjusted_rand_score(model.assignment(), model2.assignment()) == 1.0
    assert all(r["changed"] == 0 for r in trace2)
    # new experiences of known situations join the existing clusters; old ones stay put
    extra = synthetic_problem(
        n_policies=300, n_sim=12, n_clusters=4, per_cluster=2, n_obs=(15, 20), seed=2
    )
    rng = np.random.default_rng(0)
    new = []
    for i, lab in enumerate(extra.labels):
        p = rng.integers(0, 300, size=16)
        y = problem.cluster_outcomes[lab, p] + rng.normal(0, 0.02, size=(16, 3))
        new.append(Experience(f"new{i}", p, y))
    model3, _ = run(
        problem,
        exps=problem.experiences + new,
        init=model,
        cfg={"sweeps": 2, "burn_in": 0, "seed": 3},
    )
    old = model3.assignment(model.experience_ids)
    assert adjusted_rand_score(model.assignment(), old) == 1.0
    labels = np.r_[problem.labels, extra.labels]
    assert adjusted_rand_score(labels, model3.assignment()) >= 0.9


def test_init_from_assignment(problem):
    truth = problem.labels
    model, trace = run(problem, init=truth, cfg={"sweeps": 2, "burn_in": 0})
    assert adjusted_rand_score(truth, model.assignment()) == 1.0
    assert all(r["n_clusters"] == 4 for r in trace)


def test_single_experience_gets_matching_condition_prior(problem):
    rng = np.random.default_rng(11)
    m = 7
    p = rng.integers(0, 300, size=20)
    y = problem.sim_outcomes[m, p] + rng.normal(0, 0.01, size=(20, 3))
    default = tuple(Kernel("matern52", [0.5, 0.5], 1e-3, 1e-4) for _ in range(3))
    model, _ = run(
        problem,
        exps=[Experience("solo", p, y)],
        cfg={"sweeps": 2, "burn_in": 0, "default_kernels": default, "fit_kernels": False},
    )
    assert model.n_clusters == 1
    (cl,) = model.clusters
    assert cl.source == m + 1 and cl.members == ("solo",) and cl.weight == 1.0
    assert cl.kernels == default
    mu = cl.mean(problem.intact, problem.vectors)
    err = np.sqrt(np.mean((mu - problem.sim_outcomes[m]) ** 2))
    others = [np.sqrt(np.mean((mu - s) ** 2)) for j, s in enumerate(problem.sim_outcomes) if j != m]
    assert err < 0.01 < min(others)


def test_config_validation():
    with pytest.raises(ValueError):
        DPConfig(sweeps=-1)
    with pytest.raises(ValueError):
        DPConfig(new_cluster_likelihood="nope")
    with pytest.raises(ValueError):
        DPConfig(default_kernels=(Kernel("se", [1.0], 1.0, 1.0),))
    d = DPConfig(default_kernels=tuple(Kernel("se", [1.0], 1.0, 0.1) for _ in range(3))).to_dict()
    assert d["default_kernels"][0]["kind"] == "se" and d["concentration"] > 0


def test_wrongly_merged_or_split_start_is_repaired(problem):
    truth = problem.labels
    merged = np.where(truth == 1, 0, truth)  # two situations in one cluster
    model, trace = run(problem, init=merged, cfg={"sweeps": 3, "burn_in": 0})
    assert adjusted_rand_score(truth, model.assignment()) == 1.0
    split = truth.copy()
    split[np.flatnonzero(truth == 2)[::2]] = 9  # one situation in two clusters
    model2, trace2 = run(problem, init=split, cfg={"sweeps": 3, "burn_in": 0})
    assert adjusted_rand_score(truth, model2.assignment()) == 1.0
    assert all("splits" in r and "merges" in r for r in trace + trace2)


def test_seed_keys_follow_robots_and_ordinals_not_experience_ids():
    import pandas as pd

    from clusterte.reclustering import robot_order, robot_seed_keys
    from clusterte.seeding import experience_key

    records = pd.DataFrame(
        {
            "experience_id": ["robot-00002-epAAAA", "robot-00001-epBBBB", "robot-00001-epCCCC"],
            "robot_id": ["robot-00002", "robot-00001", "robot-00001"],
            "ordinal": [0, 0, 1],
        }
    )
    keys = robot_seed_keys(records)
    assert keys["robot-00001-epCCCC"] == experience_key("robot-00001", 1)
    assert len(set(keys.values())) == 3
    renamed = records.assign(experience_id=["x", "y", "z"])
    assert sorted(robot_seed_keys(renamed).values()) == sorted(keys.values())
    exps = [(e, None, None) for e in records["experience_id"]]
    assert [e[0] for e in robot_order(exps, records)] == [
        "robot-00001-epBBBB",
        "robot-00001-epCCCC",
        "robot-00002-epAAAA",
    ]
    with pytest.raises(ValueError, match="ordinal"):
        experience_key("robot-00001", -1)


def test_fit_partition_fits_the_given_clusters_without_a_dp():
    """fleet_pooled (one label) and proposed_truth (the hidden labels) of issue #22."""
    from clusterte.dp import DPConfig, default_kernels_for, fit_partition, synthetic_problem

    prob = synthetic_problem(n_policies=120, n_clusters=3, per_cluster=10, noise=0.01, seed=4)
    args = (prob.features, prob.intact, prob.vectors, prob.sim_outcomes)
    cfg = DPConfig(sweeps=2, burn_in=0, seed=0)
    truth = fit_partition(prob.experiences, prob.labels + 7, *args, cfg)
    assert truth.n_clusters == 3
    assert adjusted_rand_score(prob.labels, truth.assignment()) == 1.0
    assert sorted(c.weight for c in truth.clusters) == pytest.approx(
        sorted(np.bincount(prob.labels) / len(prob.labels))
    )
    pooled = fit_partition(prob.experiences, np.zeros(len(prob.labels), int), *args, cfg)
    assert pooled.n_clusters == 1 and pooled.clusters[0].weight == 1.0
    assert len(pooled.clusters[0].members) == len(prob.experiences)
    # Kernels are learned (not the defaults), and one prior explains three situations worse.
    assert pooled.clusters[0].kernels != default_kernels_for(*args[:2], prob.sim_outcomes)
    assert truth.trace[-1]["log_lik"] > pooled.trace[-1]["log_lik"]
    with pytest.raises(ValueError, match="needs a label"):
        fit_partition(prob.experiences, {prob.experiences[0].id: 0}, *args, cfg)
