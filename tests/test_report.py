"""Tests for clusterte.report on small synthetic actions frames."""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pytest
from matplotlib.figure import Figure

from clusterte import report
from clusterte.plotting import plt

N_TARGETS = 3
MAX_ACTIONS = 5
TARGETS = [(1.0, 0.0), (1.0, 1.0), (0.0, 1.0)]


def episode(
    method: str,
    case: str,
    plan,
    test_set: str = "seen",
    fraction: str = "1.00",
    progress: float = 0.1,
    err: float = 0.0,
    condition: str = "cond-a",
    top_weight: float = 0.5,
    replicate: str | None = None,
) -> list[dict]:
    """Rows of one episode; ``plan`` is [(n_actions, reached_on_last), ...] per started target.

    Without ``replicate`` the rows have no ``replicate`` column (an older frame)."""
    rows, step, x, y = [], 0, 0.0, 0.0
    for t_idx, (n, reached) in enumerate(plan):
        tx, ty = TARGETS[t_idx]
        for k in range(n):
            hit = bool(reached and k == n - 1)
            rows.append(
                {
                    "robot_id": f"test-{case}",
                    "experience_id": f"{case}-{method}-{fraction}",
                    "method": method,
                    "step": step,
                    "target_index": t_idx,
                    "target_x": tx,
                    "target_y": ty,
                    "policy_id": step % 7,
                    "pred_dx": progress + err,
                    "pred_dy": 0.0,
                    "pred_dyaw": 0.0,
                    "pred_sd_dx": 0.01,
                    "pred_sd_dy": 0.01,
                    "dx": progress,
                    "dy": 0.0,
                    "dyaw": 0.0,
                    "start_x": x,
                    "start_y": y,
                    "start_yaw": 0.0,
                    "end_x": x + progress,
                    "end_y": y,
                    "end_yaw": 0.0,
                    "distance_before": 1.0,
                    "distance_after": 1.0 - progress,
                    "reached": hit,
                    "collision": step == 1,
                    "flipped": False,
                    "valid": True,
                    "time": 3.0 * (step + 1),
                    "plan_seconds": 0.01,
                    "top_weight": min(1.0, top_weight + 0.05 * step),
                    "top_component": 0,
                    "weights": "0.5000,0.5000",
                    "test_set": test_set,
                    "condition": "intact" if test_set == "reference" else condition,
                    "case": case,
                    "fleet_fraction": fraction,
                }
            )
            if replicate is not None:
                rows[-1]["replicate"] = replicate
            x += progress
            step += 1
    return rows


def study(
    n_seen: int = 4, n_novel: int = 2, seed: int = 0, oracles: tuple[str, ...] = ()
) -> pd.DataFrame:
    """Several methods on shared cases, a reference per case, and a proposed_hybrid collab run.

    ``oracles`` are added with a better prior than ``rte`` (fewer actions, smaller error)."""
    rng = np.random.default_rng(seed)
    rows = []
    cases = [(f"seen-{k:03d}", "seen") for k in range(n_seen)]
    cases += [(f"novel-00-{s}", "novel") for s in range(n_novel)]
    for case, ts in cases:
        j = int(rng.integers(0, 2))
        rows += episode("no_adapt", case, [(5, False)] * 3, ts, progress=0.02, err=0.2)
        rows += episode("rte", case, [(4, True), (3 + j, True), (5, False)], ts, progress=0.06)
        rows += episode(
            "proposed_hybrid", case, [(2, True), (2 + j, True), (3, True)], ts, progress=0.1
        )
        rows += episode("no_adapt", case, [(2, True)] * 3, "reference", progress=0.12)
        for o in oracles:
            plan = [(1, True), (1 + j, True), (2, True)]
            rows += episode(o, case, plan, ts, progress=0.11, err=0.01)
        if ts == "seen":
            rows += episode("proposed_hybrid", case, [(3, True), (4, True), (5, False)], ts, "0.50")
    return pd.DataFrame(rows)


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    plt.close("all")


# ---- episode metrics ---------------------------------------------------------------------------
def test_actions_per_target_counts_missed_and_never_started_as_budget():
    # target 0 reached in 2 actions, target 1 missed after 3 actions (episode cut short),
    # target 2 never started: (2 + 5 + 5) / 3.
    actions = pd.DataFrame(episode("rte", "seen-000", [(2, True), (3, False)]))
    ep = report.episode_metrics(actions, N_TARGETS, MAX_ACTIONS)
    assert len(ep) == 1
    row = ep.iloc[0]
    assert row["actions_per_target"] == pytest.approx((2 + 5 + 5) / 3)
    assert row["success_rate"] == pytest.approx(1 / 3)
    assert row["targets_started"] == 2
    assert row["n_actions"] == 5
    assert row["collisions"] == 1
    assert row["progress_per_action"] == pytest.approx(0.1)
    assert row["prediction_error"] == pytest.approx(0.0)


def test_episode_metrics_keys_and_prediction_error_over_valid_actions():
    rows = episode("rte", "c1", [(2, True)] * 3, err=0.3)
    rows[0]["valid"] = False
    rows[0]["pred_dx"] = 100.0  # an invalid action's error must not count
    actions = pd.DataFrame(
        rows
        + episode("no_adapt", "c1", [(5, False)] * 3)
        + episode("no_adapt", "c1", [(1, True)] * 3, "reference")
    )
    ep = report.episode_metrics(actions, N_TARGETS, MAX_ACTIONS)
    # the reference episode shares method and case with the test no_adapt one but stays apart
    assert len(ep) == 3
    rte = ep[ep["method"] == "rte"].iloc[0]
    assert rte["prediction_error"] == pytest.approx(0.3)
    assert rte["actions_per_target"] == pytest.approx(2.0)
    na = ep[(ep["method"] == "no_adapt") & (ep["test_set"] == "seen")].iloc[0]
    assert na["actions_per_target"] == MAX_ACTIONS
    assert na["success_rate"] == 0.0
    assert {"method", "case", "condition", "test_set", "fleet_fraction"} <= set(ep.columns)
    assert list(ep.columns) == list(report.EPISODE_COLUMNS)
    assert report.EPISODE_KEYS[-1] == "replicate"
    assert report.EPISODE_KEYS[:-1] == report.CASE_KEYS
    assert set(ep["replicate"]) == {"0"}  # an older frame without replicates is replicate "0"


def test_target_index_out_of_range_raises():
    actions = pd.DataFrame(episode("rte", "c", [(1, True)] * 3))
    with pytest.raises(ValueError):
        report.episode_metrics(actions, 2, MAX_ACTIONS)


# ---- capability --------------------------------------------------------------------------------
def test_capability_is_one_for_method_identical_to_reference_and_nan_without_reference():
    plan = [(2, True), (3, True), (5, False)]
    actions = pd.DataFrame(
        episode("rte", "c1", plan, progress=0.08)
        + episode("no_adapt", "c1", plan, "reference", progress=0.08)
        + episode("proposed_hybrid", "c1", plan, progress=0.04)
        + episode("rte", "c2", plan, progress=0.08)  # no reference for c2
    )
    cap = report.capability_recovered(report.episode_metrics(actions, N_TARGETS, MAX_ACTIONS))
    get = cap.set_index(["test_set", "method", "case"])["capability_recovered"]
    assert get[("seen", "rte", "c1")] == pytest.approx(1.0)
    assert get[("seen", "proposed_hybrid", "c1")] == pytest.approx(0.5)
    assert math.isnan(get[("seen", "rte", "c2")])
    assert math.isnan(get[("reference", "no_adapt", "c1")])


# ---- statistics --------------------------------------------------------------------------------
def synthetic_episodes(n_cases: int, shift: float, seed: int = 0) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    rows = []
    for k in range(n_cases):
        base = rng.uniform(3, 6)
        for m, v in (("proposed_hybrid", base - shift + rng.normal(0, 0.3)), ("rte", base)):
            rows.append(
                {
                    "method": m,
                    "case": f"seen-{k:03d}",
                    "test_set": "seen",
                    "fleet_fraction": "1.00",
                    "actions_per_target": v,
                    "success_rate": 1.0,
                }
            )
    return pd.DataFrame(rows)


def test_paired_test_detects_clear_difference():
    eps = synthetic_episodes(20, shift=1.5)
    t = report.paired_test(eps, "actions_per_target", "proposed_hybrid", "rte", "seen")
    assert t["n_pairs"] == 20
    assert t["p_value"] < 0.05
    assert t["significant"] is True
    assert t["mean_difference"] < 0
    assert t["ci"][0] <= t["mean_difference"] <= t["ci"][1]
    assert t["ci"][1] < 0
    assert t["better"] == "proposed_hybrid"  # lower actions per target is better
    json.dumps(t, allow_nan=False)


def test_paired_test_identical_methods_gives_p_one():
    eps = synthetic_episodes(20, shift=1.5)
    t = report.paired_test(eps, "success_rate", "proposed_hybrid", "rte", "seen")
    assert t["p_value"] == 1.0
    assert t["all_zero"] is True
    assert t["test"] == "all differences zero"
    assert t["mean_difference"] == 0.0
    assert t["better"] == "tie"
    assert t["significant"] is False


def test_paired_test_direction_for_higher_is_better():
    eps = synthetic_episodes(20, shift=1.5)
    eps["success_rate"] = -eps["actions_per_target"]
    t = report.paired_test(eps, "success_rate", "proposed_hybrid", "rte", "seen")
    assert t["mean_difference"] > 0 and t["better"] == "proposed_hybrid"


def test_paired_test_pairs_only_shared_cases_and_main_fraction():
    eps = synthetic_episodes(10, shift=1.0)
    eps = eps[~((eps["method"] == "rte") & (eps["case"] == "seen-000"))]
    extra = eps[eps["method"] == "proposed_hybrid"].assign(
        fleet_fraction="0.50", actions_per_target=99.0
    )
    t = report.paired_test(
        pd.concat([eps, extra]), "actions_per_target", "proposed_hybrid", "rte", "seen"
    )
    assert t["n_pairs"] == 9
    assert t["mean_a"] < 10


def test_bootstrap_ci_contains_mean_and_narrows():
    rng = np.random.default_rng(1)
    small = rng.normal(2.0, 1.0, 20)
    large = rng.normal(2.0, 1.0, 2000)
    lo_s, hi_s = report.bootstrap_ci(small, 1000, np.random.default_rng(0))
    lo_l, hi_l = report.bootstrap_ci(large, 1000, np.random.default_rng(0))
    assert lo_s <= small.mean() <= hi_s
    assert lo_l <= large.mean() <= hi_l
    assert (hi_l - lo_l) < (hi_s - lo_s) / 3
    again = report.bootstrap_ci(small, 1000, np.random.default_rng(0))
    assert again == (lo_s, hi_s)
    assert all(math.isnan(v) for v in report.bootstrap_ci([], 10, np.random.default_rng(0)))
    assert report.bootstrap_ci([3.0, np.nan], 10, np.random.default_rng(0)) == (3.0, 3.0)


# ---- summary and markdown ----------------------------------------------------------------------
def test_summarize_is_json_and_uses_largest_fraction():
    actions = study()
    eps = report.capability_recovered(report.episode_metrics(actions, N_TARGETS, MAX_ACTIONS))
    # a case without a reference -> NaN capability, must come out as null
    eps.loc[eps["case"] == "seen-000", "capability_recovered"] = np.nan
    summary = report.summarize(eps, ["no_adapt", "rte"], n_boot=200, seed=0)
    text = json.dumps(summary, allow_nan=False)
    assert json.loads(text) == summary
    assert set(summary["methods"]) == {"seen", "novel", "reference"}
    seen = summary["methods"]["seen"]
    assert list(seen) == ["no_adapt", "rte", "proposed_hybrid"]
    assert seen["proposed_hybrid"]["n"] == 4  # the 0.50-fraction episodes are excluded
    assert seen["proposed_hybrid"]["actions_per_target"] < seen["rte"]["actions_per_target"]
    lo, hi = seen["rte"]["actions_per_target_ci"]
    assert lo <= seen["rte"]["actions_per_target"] <= hi
    assert seen["proposed_hybrid"]["capability_recovered_n"] == 3
    assert summary["methods"]["reference"]["no_adapt"]["capability_recovered"] is None
    assert set(summary["tests"]) == {"seen", "novel"}
    tests = summary["tests"]["seen"]
    assert set(tests) == {"proposed_hybrid_vs_no_adapt", "proposed_hybrid_vs_rte"}
    assert set(tests["proposed_hybrid_vs_rte"]) == {
        "actions_per_target",
        "success_rate",
        "capability_recovered",
    }
    assert tests["proposed_hybrid_vs_rte"]["actions_per_target"]["n_pairs"] == 4
    assert tests["proposed_hybrid_vs_rte"]["capability_recovered"]["n_pairs"] == 3
    for name in ("actions_per_reached_target", "miss_rate", "flips"):
        assert name in report.SUMMARY_METRICS and name in report.LOWER_IS_BETTER
        assert seen["rte"][f"{name}_n"] == 4
    assert seen["rte"]["miss_rate"] == pytest.approx(1 - seen["rte"]["success_rate"])
    assert seen["rte"]["actions_per_reached_target"] < seen["rte"]["actions_per_target"]
    assert summary["controls"] == {}  # no oracle in this study
    assert summary["calibration"] == {}
    assert set(summary["by_condition"]) == {"seen", "novel", "reference"}
    # summarize also works on raw episode metrics (computes capability itself)
    raw = report.episode_metrics(actions, N_TARGETS, MAX_ACTIONS)
    json.dumps(report.summarize(raw, ["rte"], n_boot=50), allow_nan=False)


def test_markdown_contains_every_method():
    actions = study()
    eps = report.capability_recovered(report.episode_metrics(actions, N_TARGETS, MAX_ACTIONS))
    md = report.markdown_table(report.summarize(eps, ["no_adapt", "rte"], n_boot=100))
    for name in ("no_adapt", "rte", "proposed_hybrid", "proposed_hybrid_vs_rte", "seen", "novel"):
        assert name in md
    assert "Wilcoxon" in md


# ---- per-index error and plots -----------------------------------------------------------------
def test_prediction_error_by_index():
    actions = study(n_seen=2, n_novel=0)
    err = report.prediction_error_by_index(actions)
    assert list(err.columns) == ["method", "test_set", "action_index", "error", "n"]
    na = err[(err["method"] == "no_adapt") & (err["test_set"] == "seen")]
    assert np.allclose(na["error"], 0.2)
    first = err[(err["method"] == "proposed_hybrid") & (err["action_index"] == 0)].iloc[0]
    assert first["n"] == 2  # fraction-0.50 episodes excluded


def test_plots_return_figures():
    actions = study(n_seen=3, n_novel=2)
    eps = report.capability_recovered(report.episode_metrics(actions, N_TARGETS, MAX_ACTIONS))
    figs = [
        report.plot_learning_curves(actions, N_TARGETS),
        report.plot_prediction_error(actions),
        report.plot_cluster_weights(actions),
        report.plot_cluster_weights(actions, method="missing"),
        report.plot_paths(actions, "seen-000", [-1.5, 1.5, -1.5, 1.5]),
        report.plot_paths(actions, "no-such-case", (-1.5, 1.5, -1.5, 1.5)),
        report.plot_collab_curve(eps[eps["method"].isin(["proposed_hybrid", "rte"])], n_boot=100),
    ]
    for fig in figs:
        assert isinstance(fig, Figure)
        fig.canvas.draw()


def test_plot_paths_draws_targets_with_the_callers_radius():
    from matplotlib.patches import Circle

    actions = study(n_seen=1, n_novel=0)

    def radii(fig):
        return {p.radius for ax in fig.axes for p in ax.patches if isinstance(p, Circle)}

    bounds = (-1.5, 1.5, -1.5, 1.5)
    default = report.plot_paths(actions, "seen-000", bounds)
    wide = report.plot_paths(actions, "seen-000", bounds, target_radius=0.4)
    assert radii(default) == {0.25} and radii(wide) == {0.4}
    assert report.METHOD_ORDER[0] == "no_adapt" and "proposed_hybrid" in report.METHOD_ORDER


# ---- replicates, new episode metrics -----------------------------------------------------------
def test_actions_per_reached_target_and_miss_rate():
    # targets 0 and 1 reached in 2 and 4 actions, target 2 missed after 3: reached mean 3
    actions = pd.DataFrame(
        episode("rte", "c1", [(2, True), (4, True), (3, False)])
        + episode("no_adapt", "c1", [(5, False)] * 3)
    )
    ep = report.episode_metrics(actions, N_TARGETS, MAX_ACTIONS).set_index("method")
    assert ep.loc["rte", "actions_per_reached_target"] == pytest.approx(3.0)
    assert ep.loc["rte", "actions_per_target"] == pytest.approx((2 + 4 + 5) / 3)
    assert ep.loc["rte", "miss_rate"] == pytest.approx(1 / 3)
    assert math.isnan(ep.loc["no_adapt", "actions_per_reached_target"])  # nothing reached
    assert ep.loc["no_adapt", "miss_rate"] == 1.0


def test_prediction_error_counts_flipped_actions_and_skips_non_finite():
    rows = episode("rte", "c1", [(3, True)] * 3, err=0.3)
    rows[0].update(valid=False, flipped=True, pred_dx=rows[0]["dx"] + 0.9)  # a flip is data
    rows[1].update(valid=False, flipped=False, dx=math.nan, dy=math.nan)  # non-finite rollout
    ep = report.episode_metrics(pd.DataFrame(rows), N_TARGETS, MAX_ACTIONS).iloc[0]
    assert ep["prediction_error"] == pytest.approx((0.9 + 0.3 * 7) / 8)
    assert ep["flips"] == 1
    err = report.prediction_error_by_index(pd.DataFrame(rows))
    assert 1 not in set(err["action_index"]) and err.loc[0, "error"] == pytest.approx(0.9)


def replicated_actions() -> pd.DataFrame:
    """Two cases, rte and proposed_hybrid, two replicates each (replicate 1 of rte on c1 is worse)."""
    rows = []
    for case in ("c1", "c2"):
        for rep in ("0", "1"):
            rte_plan = [(4, True), (4, True), (5, False)] if case == "c1" and rep == "1" else None
            rows += episode("rte", case, rte_plan or [(2, True)] * 3, replicate=rep)
            rows += episode("proposed_hybrid", case, [(1, True)] * 3, replicate=rep)
            rows += episode("no_adapt", case, [(1, True)] * 3, "reference", replicate=rep)
    return pd.DataFrame(rows)


def test_replicates_are_averaged_per_case_and_pairing_stays_by_case():
    eps = report.episode_metrics(replicated_actions(), N_TARGETS, MAX_ACTIONS)
    assert len(eps) == 12 and set(eps["replicate"]) == {"0", "1"}
    cases = report.case_metrics(eps)
    assert len(cases) == 6
    assert (cases["n_replicates"] == 2).all()
    rte = cases[cases["method"] == "rte"].set_index("case")
    assert rte.loc["c1", "actions_per_target"] == pytest.approx((2.0 + 13 / 3) / 2)
    assert rte.loc["c1", "actions_per_reached_target"] == pytest.approx((2.0 + 4.0) / 2)
    assert rte.loc["c1", "miss_rate"] == pytest.approx((0 + 1 / 3) / 2)
    assert rte.loc["c2", "actions_per_target"] == pytest.approx(2.0)
    assert rte.loc["c1", "condition"] == "cond-a"
    assert "replicate" not in cases.columns
    # case rows pass through unchanged (n_replicates summed, not reset)
    again = report.case_metrics(cases)
    pd.testing.assert_frame_equal(again, cases)
    # the statistics refuse replicate rows and pair case rows by case
    with pytest.raises(ValueError, match="case_metrics"):
        report.paired_test(eps, "actions_per_target", "proposed_hybrid", "rte", "seen")
    with pytest.raises(ValueError, match="case_metrics"):
        report.summarize(eps, ["rte"], n_boot=20)
    t = report.paired_test(cases, "actions_per_target", "proposed_hybrid", "rte", "seen")
    assert t["n_pairs"] == 2
    assert t["mean_b"] == pytest.approx(((2.0 + 13 / 3) / 2 + 2.0) / 2)
    summary = report.summarize(cases, ["rte"], n_boot=20)
    assert summary["methods"]["seen"]["rte"]["n"] == 2


def test_capability_recovered_on_episode_and_case_level():
    actions = replicated_actions()
    actions.loc[
        (actions["test_set"] == "reference") & (actions["replicate"] == "1"), ["distance_after"]
    ] = 1.0 - 0.3  # reference progress 0.1 and 0.3 per action: mean 0.2
    eps = report.episode_metrics(actions, N_TARGETS, MAX_ACTIONS)
    on_eps = report.capability_recovered(eps)
    rte = on_eps[(on_eps["method"] == "rte") & (on_eps["test_set"] == "seen")]
    assert np.allclose(rte["reference_progress"], 0.2)
    assert np.allclose(rte["capability_recovered"], 0.5)
    on_cases = report.capability_recovered(report.case_metrics(eps))
    rte = on_cases[(on_cases["method"] == "rte") & (on_cases["test_set"] == "seen")]
    assert np.allclose(rte["capability_recovered"], 0.5)


# ---- detectable difference ---------------------------------------------------------------------
def test_detectable_difference_matches_normal_approximation_for_large_n():
    from scipy import stats

    sd, n = 1.7, 5000
    approx = (stats.norm.ppf(0.975) + stats.norm.ppf(0.8)) * sd / math.sqrt(n)
    assert report.detectable_difference(sd, n) == pytest.approx(approx, rel=2e-3)
    assert report.detectable_difference(sd, n, power_level=0.9) > approx


def test_detectable_difference_has_the_requested_power_for_small_n():
    from scipy import stats

    sd, n = 0.8, 6
    delta = report.detectable_difference(sd, n)
    tc = stats.t.ppf(0.975, n - 1)
    ncp = delta * math.sqrt(n) / sd
    assert stats.nct.sf(tc, n - 1, ncp) == pytest.approx(0.8, abs=1e-3)
    power = stats.nct.sf(tc, n - 1, ncp) + stats.nct.sf(tc, n - 1, -ncp)  # both tails
    assert power == pytest.approx(0.8, abs=1e-9)
    # Monte Carlo: paired t-tests on data with that true mean difference reject ~80 % of the time
    rng = np.random.default_rng(0)
    d = rng.normal(delta, sd, size=(40_000, n))
    rejected = stats.ttest_1samp(d, 0.0, axis=1).pvalue < 0.05
    assert rejected.mean() == pytest.approx(0.8, abs=0.01)
    # small samples need more than the normal approximation
    assert delta > (stats.norm.ppf(0.975) + stats.norm.ppf(0.8)) * sd / math.sqrt(n)
    # two pairs (df = 1, where scipy's lower-tail cdf underflows to NaN) still solve
    d2 = report.detectable_difference(sd, 2)
    t2 = stats.t.ppf(0.975, 1)
    assert stats.nct.sf(t2, 1, d2 * math.sqrt(2) / sd) == pytest.approx(0.8, abs=1e-3)
    assert math.isnan(report.detectable_difference(sd, 1))
    assert report.detectable_difference(0.0, 10) == 0.0
    with pytest.raises(ValueError):
        report.detectable_difference(sd, n, power_level=0.01)


def test_paired_test_reports_sd_and_detectable_difference():
    eps = synthetic_episodes(12, shift=1.0)
    t = report.paired_test(eps, "actions_per_target", "proposed_hybrid", "rte", "seen")
    a = eps[eps["method"] == "proposed_hybrid"].set_index("case")["actions_per_target"]
    b = eps[eps["method"] == "rte"].set_index("case")["actions_per_target"]
    sd = float(np.std((a - b).to_numpy(), ddof=1))
    assert t["sd_difference"] == pytest.approx(sd)
    assert t["detectable_difference"] == pytest.approx(report.detectable_difference(sd, 12))
    assert t["power_level"] == 0.8
    t90 = report.paired_test(
        eps, "actions_per_target", "proposed_hybrid", "rte", "seen", power_level=0.9
    )
    assert t90["detectable_difference"] > t["detectable_difference"]
    one = eps[eps["case"] == "seen-000"]
    t1 = report.paired_test(one, "actions_per_target", "proposed_hybrid", "rte", "seen")
    assert t1["n_pairs"] == 1
    assert t1["sd_difference"] is None and t1["detectable_difference"] is None
    json.dumps(t, allow_nan=False)


# ---- controls, situations, calibration ---------------------------------------------------------
def study_cases(**kwargs) -> pd.DataFrame:
    eps = report.episode_metrics(study(**kwargs), N_TARGETS, MAX_ACTIONS)
    return report.capability_recovered(report.case_metrics(eps))


def test_controls_only_where_an_oracle_and_rte_are_present():
    cases = study_cases(oracles=("oracle", "oracle_rf"))
    summary = report.summarize(cases, ["no_adapt", "rte"], n_boot=50)
    json.dumps(summary, allow_nan=False)
    assert set(summary["controls"]) == {"seen", "novel"}  # not the reference set
    seen = summary["controls"]["seen"]
    assert set(seen) == {"oracle_vs_rte", "oracle_rf_vs_rte"}
    assert set(seen["oracle_vs_rte"]) == set(report.CONTROL_METRICS)
    assert "prediction_error" in report.CONTROL_METRICS
    apt = seen["oracle_vs_rte"]["actions_per_target"]
    assert apt["method_a"] == "oracle" and apt["method_b"] == "rte" and apt["n_pairs"] == 4
    assert apt["better"] == "oracle" and apt["mean_difference"] < 0
    pe = seen["oracle_vs_rte"]["prediction_error"]  # the study's oracle errs by 0.01, rte by 0
    assert pe["n_pairs"] == 4 and pe["mean_difference"] == pytest.approx(0.01)
    # the proposed_hybrid tests are unchanged by the controls
    assert set(summary["tests"]["seen"]) == {
        "proposed_hybrid_vs_no_adapt",
        "proposed_hybrid_vs_rte",
    }
    # one oracle only
    only = report.summarize(study_cases(oracles=("oracle_rf",)), ["rte"], n_boot=20)
    assert set(only["controls"]["seen"]) == {"oracle_rf_vs_rte"}
    # an oracle without rte: no control
    no_rte = cases[cases["method"] != "rte"]
    assert report.summarize(no_rte, ["no_adapt"], n_boot=20)["controls"] == {}


def test_by_condition_numbers():
    rows = (
        episode("rte", "c1", [(2, True)] * 3, condition="cond-a")
        + episode("rte", "c2", [(4, True), (4, True), (5, False)], condition="cond-a")
        + episode("rte", "c3", [(5, False)] * 3, condition="cond-b")
        + episode("proposed_hybrid", "c1", [(1, True)] * 3, condition="cond-a")
        + episode("rte", "c1", [(5, False)] * 3, condition="cond-a", fraction="0.50")
    )
    rows[0].update(flipped=True, valid=False)
    cases = report.case_metrics(report.episode_metrics(pd.DataFrame(rows), N_TARGETS, MAX_ACTIONS))
    out = report.by_condition(cases)
    assert list(out) == ["seen"] and list(out["seen"]) == ["cond-a", "cond-b"]
    a = out["seen"]["cond-a"]
    assert list(a) == ["rte", "proposed_hybrid"]
    assert a["rte"]["actions_per_target"] == pytest.approx((2 + 13 / 3) / 2)
    assert a["rte"]["actions_per_reached_target"] == pytest.approx((2 + 4) / 2)
    assert a["rte"]["miss_rate"] == pytest.approx((0 + 1 / 3) / 2)
    assert a["rte"]["flips"] == pytest.approx(0.5)
    assert a["rte"]["prediction_error"] == pytest.approx(0.0)
    assert a["rte"]["n_cases"] == 2
    assert (
        a["proposed_hybrid"]["n_cases"] == 1 and a["proposed_hybrid"]["actions_per_target"] == 1.0
    )
    b = out["seen"]["cond-b"]["rte"]
    assert b["actions_per_target"] == 5.0 and b["miss_rate"] == 1.0 and b["n_cases"] == 1
    assert math.isnan(b["actions_per_reached_target"])
    summary = report.summarize(cases, ["rte"], n_boot=20)
    json.dumps(summary, allow_nan=False)
    assert summary["by_condition"]["seen"]["cond-b"]["rte"]["actions_per_reached_target"] is None
    assert summary["by_condition"]["seen"]["cond-a"]["rte"]["n_cases"] == 2


def calibration_actions(n: int, sd_true: float, sd_pred: float, method: str, seed: int = 0):
    rng = np.random.default_rng(seed)
    pred = rng.uniform(-0.5, 0.5, size=(n, 3))
    obs = pred + rng.normal(0.0, sd_true, size=(n, 3))
    return pd.DataFrame(
        {
            "test_set": "seen",
            "method": method,
            "fleet_fraction": "1.00",
            "dx": obs[:, 0],
            "dy": obs[:, 1],
            "dyaw": obs[:, 2],
            "pred_dx": pred[:, 0],
            "pred_dy": pred[:, 1],
            "pred_dyaw": pred[:, 2],
            "pred_sd_dx": sd_pred,
            "pred_sd_dy": sd_pred,
            "pred_sd_dyaw": sd_pred,
            "valid": True,
            "flipped": False,
        }
    )


def test_calibration_rms_z_on_gaussian_errors():
    actions = pd.concat(
        [
            calibration_actions(20_000, 0.1, 0.1, "rte", seed=1),
            calibration_actions(20_000, 0.1, 0.05, "proposed_hybrid", seed=2),  # sd half the truth
            calibration_actions(50, 0.1, 1e-6, "no_adapt").assign(fleet_fraction="0.50"),
        ],
        ignore_index=True,
    )
    cal = report.calibration(actions)
    assert list(cal.columns) == list(report.CALIBRATION_COLUMNS)
    assert set(cal["method"]) == {"rte", "proposed_hybrid"}  # largest fleet fraction only
    assert list(cal["method"].unique()) == ["rte", "proposed_hybrid"]  # report order
    get = cal.set_index(["method", "dim"])
    for dim in report.CALIBRATION_DIMS:
        assert get.loc[("rte", dim), "rms_z"] == pytest.approx(1.0, abs=0.03)
        assert get.loc[("rte", dim), "within_2sd"] == pytest.approx(0.954, abs=0.01)
        assert abs(get.loc[("rte", dim), "mean_z"]) < 0.03
        assert get.loc[("proposed_hybrid", dim), "rms_z"] == pytest.approx(2.0, abs=0.06)
        assert get.loc[("rte", dim), "n"] == 20_000
    summary = report.calibration_summary(cal)
    assert set(summary["seen"]) == {"rte", "proposed_hybrid"}
    assert summary["seen"]["rte"]["dx"] == pytest.approx(get.loc[("rte", "dx"), "rms_z"])
    cases = study_cases()
    full = report.summarize(cases, ["rte"], n_boot=20, calibration=cal)
    assert full["calibration"] == json.loads(json.dumps(summary))


def test_calibration_wraps_dyaw_and_uses_observed_finite_rows():
    actions = calibration_actions(4, 0.1, 0.1, "rte")
    actions["pred_dyaw"] = math.pi - 0.05
    actions["dyaw"] = -math.pi + 0.05  # 0.1 rad past the seam, not 2 pi - 0.1
    actions.loc[0, ["valid", "flipped"]] = [False, True]  # a flip: observed, counts
    actions.loc[1, ["valid", "flipped", "dyaw"]] = [False, False, 3.0]  # not observed
    actions.loc[2, "pred_sd_dyaw"] = 0.0  # no positive sd: left out
    cal = report.calibration(actions).set_index("dim")
    assert cal.loc["dyaw", "n"] == 2
    assert cal.loc["dyaw", "rms_z"] == pytest.approx(1.0)
    assert cal.loc["dyaw", "mean_z"] == pytest.approx(1.0)
    assert cal.loc["dx", "n"] == 3
    # an older frame without pred_sd_dyaw: no dyaw calibration
    old = report.calibration(actions.drop(columns="pred_sd_dyaw"))
    assert set(old["dim"]) == {"dx", "dy"}
    assert report.calibration(actions.iloc[:0]).empty


def test_markdown_contains_the_new_sections_in_order():
    cases = study_cases(oracles=("oracle",))
    cal = report.calibration(study(oracles=("oracle",)))
    summary = report.summarize(cases, ["no_adapt", "rte"], n_boot=50, calibration=cal)
    md = report.markdown_table(summary)
    for text in (
        "Actions / reached target ↓",
        "Miss rate ↓",
        "Flips ↓",
        "sd of differences",
        "Detectable (80 % power)",
        "### Positive control (seen)",
        "significantly beats rte",
        "oracle_vs_rte",
        "### Per situation (seen)",
        "### Calibration (seen)",
        "rms z dx",
    ):
        assert text in md, text
    seen = md[md.index("## Test set: seen") : md.index("## Test set: novel")]
    order = [
        seen.index(h)
        for h in (
            "### Positive control",
            "### Paired tests",
            "### Per situation",
            "### Calibration",
        )
    ]
    assert order == sorted(order)
    assert "| cond-a | oracle |" in seen
    # an older summary (no controls, situations, calibration, sd or detectable) still renders
    old = json.loads(json.dumps(summary))
    for key in ("controls", "by_condition", "calibration"):
        del old[key]
    for per_metric in old["tests"]["seen"].values():
        for t in per_metric.values():
            del t["sd_difference"], t["detectable_difference"]
    md_old = report.markdown_table(old)
    assert "### Paired tests (seen)" in md_old
    assert "### Positive control" not in md_old and "### Calibration" not in md_old
    assert "### Per situation" not in md_old


def test_plots_with_replicates():
    actions = replicated_actions()
    eps = report.episode_metrics(actions, N_TARGETS, MAX_ACTIONS)
    bounds = (-1.5, 1.5, -1.5, 1.5)
    first = report.plot_paths(actions, "c1", bounds)
    second = report.plot_paths(actions, "c1", bounds, replicate="1")
    titles = {ax.get_title() for ax in first.axes}
    assert "rte: 3/3 in 6 actions" in titles  # replicate "0" only, not both
    assert "rte: 2/3 in 13 actions" in {ax.get_title() for ax in second.axes}
    figs = [
        first,
        second,
        report.plot_learning_curves(actions, N_TARGETS),
        report.plot_collab_curve(eps, n_boot=20),  # replicates averaged per case first
    ]
    for fig in figs:
        assert isinstance(fig, Figure)
        fig.canvas.draw()


def test_plot_by_condition_draws_one_bar_per_situation_and_method():
    cases = pd.DataFrame(
        {
            "test_set": "seen",
            "method": ["rte", "oracle", "rte", "oracle", "rte"],
            "case": ["a", "a", "b", "b", "c"],
            "condition": ["ice", "ice", "intact", "intact", "ice"],
            "fleet_fraction": "1.00",
            "actions_per_target": [5.0, 3.0, 2.0, 2.0, 7.0],
        }
    )
    fig = report.plot_by_condition(cases, "seen")
    ax = fig.axes[0]
    widths = sorted(round(p.get_width(), 6) for p in ax.patches)
    assert widths == [2.0, 2.0, 3.0, 6.0]  # ice: rte mean(5, 7) = 6, oracle 3; intact 2, 2
    assert [t.get_text() for t in ax.get_yticklabels()] == ["ice (n=2)", "intact (n=1)"]
    assert "no novel cases" in report.plot_by_condition(cases, "novel").axes[0].texts[0].get_text()


def test_plot_wave_curve_has_one_point_per_wave():
    robots = pd.DataFrame(
        {
            "wave": [0, 0, 1, 1, 2, 2],
            "situation": ["ice", "intact"] * 3,
            "actions_per_target": [6.0, 4.0, 5.0, 3.0, 4.0, 3.0],
        }
    )
    fig = report.plot_wave_curve(robots)
    ax = fig.axes[0]
    fleet = [line for line in ax.get_lines() if line.get_linewidth() == 2][0]
    np.testing.assert_allclose(np.asarray(fleet.get_xdata(), float), [1, 2, 3])
    np.testing.assert_allclose(np.asarray(fleet.get_ydata(), float), [5.0, 4.0, 3.5])
    assert "no fleet robots" in report.plot_wave_curve(robots.iloc[:0]).axes[0].texts[0].get_text()


def test_variants_are_tested_against_the_headline_and_rte_and_change_nothing_else():
    cases = study_cases(oracles=("oracle", "proposed"))  # proposed: a better prior
    without = report.summarize(cases[cases["method"] != "proposed"], ["rte"], n_boot=50)
    summary = report.summarize(cases, ["rte"], n_boot=50, variants=("proposed", "proposed_ft"))
    json.dumps(summary, allow_nan=False)
    assert set(summary["variants"]["seen"]) == {"proposed_vs_proposed_hybrid", "proposed_vs_rte"}
    vs = summary["variants"]["seen"]["proposed_vs_proposed_hybrid"]
    assert set(vs) == set(report.VARIANT_METRICS)
    assert vs["actions_per_target"]["better"] == "proposed"
    assert vs["actions_per_target"]["n_pairs"] == 4
    # the early prediction error: the study's proposed errs by 0.01 on every action, proposed_hybrid
    # by 0
    assert summary["methods"]["seen"]["proposed"]["n"] == 4
    early = vs["prediction_error_first5"]
    assert early["mean_difference"] == pytest.approx(0.01) and early["better"] == "proposed_hybrid"
    # every other number is the same as without the variant
    for key in ("tests", "controls"):
        assert summary[key] == without[key]
    for ts, per_method in without["methods"].items():
        for m, entry in per_method.items():
            assert summary["methods"][ts][m] == entry
    assert "Beyond the seed" in report.markdown_table(summary)
    assert "Beyond the seed" not in report.markdown_table(without)


def test_holm_matches_the_step_down_formula():
    p = [0.01, 0.04, 0.03, None, 0.005, float("nan")]
    # m = 4 finite: sorted 0.005, 0.01, 0.03, 0.04 -> 4 x, 3 x, 2 x, 1 x, then running max
    assert report.holm(p) == pytest.approx([0.03, 0.06, 0.06, None, 0.02, None])
    assert report.holm([0.5, 0.9]) == [1.0, 1.0]
    assert report.holm([]) == []


def test_attribution_rows_and_primary_comparisons_come_last_and_change_nothing_else():
    cases = study_cases(oracles=("oracle", "fleet_pooled"))  # fleet_pooled: a better prior
    without = report.summarize(cases[cases["method"] != "fleet_pooled"], ["rte"], n_boot=50)
    primary = (
        ("proposed_hybrid", "rte"),
        ("fleet_pooled", "proposed_hybrid"),
        ("proposed_hybrid", "nowhere"),
    )
    summary = report.summarize(
        cases, ["rte"], n_boot=50, attribution=("fleet_pooled",), primary=primary
    )
    json.dumps(summary, allow_nan=False)
    assert set(summary["attribution"]["seen"]) == {
        "fleet_pooled_vs_proposed_hybrid",
        "fleet_pooled_vs_rte",
    }
    t = summary["attribution"]["seen"]["fleet_pooled_vs_proposed_hybrid"]["actions_per_target"]
    assert t["better"] == "fleet_pooled" and t["n_pairs"] == 4
    fam = summary["primary"]["seen"]
    assert set(fam) == {
        "proposed_hybrid_vs_rte",
        "fleet_pooled_vs_proposed_hybrid",
    }  # absent pairs skipped
    raw = [fam[k]["p_value"] for k in fam]
    assert [fam[k]["p_holm"] for k in fam] == pytest.approx(report.holm(raw))
    assert all(fam[k]["p_holm"] >= fam[k]["p_value"] for k in fam)
    for key in ("tests", "controls", "variants"):
        assert summary[key] == without[key]
    for ts, per_method in without["methods"].items():
        for m, entry in per_method.items():
            assert summary["methods"][ts][m] == entry
    md = report.markdown_table(summary)
    assert "Why it wins" in md and "Holm-adjusted" in md
    fig = report.plot_method_means(summary)
    (ax,) = [a for a in fig.axes if a.get_title() == "seen"]
    labels = [t.get_text().split(" (")[0] for t in ax.get_yticklabels()]
    assert labels == list(summary["methods"]["seen"])  # every method, attribution rows too
    plt.close(fig)
    assert "attribution" not in without and "primary" not in without


def test_probe_errors_per_step_are_summarised_last_and_change_nothing_else():
    """probe_error on steps 0 and 2 of each episode becomes probe_error_0 / _2 per episode,
    their case means are summarised per method (n counts the cases that got that far), and the
    rest of the summary is the summary without them."""
    rows = []
    for c, case in enumerate(("c0", "c1", "c2")):
        for method, base in (("rte", 0.3), ("proposed_hybrid", 0.1)):
            ep = pd.DataFrame(episode(method, case, [(2, True), (2, True), (1, True)]))
            ep["probe_error"] = np.nan
            ep.loc[ep["step"] == 0, "probe_error"] = base + 0.01 * c
            if case != "c2":  # c2's episodes are too short for a second probe
                ep.loc[ep["step"] == 2, "probe_error"] = base / 2
            rows.append(ep)
    actions = pd.concat(rows, ignore_index=True)
    ep = report.episode_metrics(actions, N_TARGETS, MAX_ACTIONS)
    assert report.probe_columns(ep.columns) == ["probe_error_0", "probe_error_2"]
    rte = ep[ep["method"] == "rte"].set_index("case")
    assert rte.loc["c1", "probe_error_0"] == pytest.approx(0.31)
    assert math.isnan(rte.loc["c2", "probe_error_2"])
    cases = report.case_metrics(ep)
    summary = report.summarize(cases, ["rte"], n_boot=50)
    json.dumps(summary, allow_nan=False)
    probe = summary["probe"]["seen"]
    assert probe["rte"]["probe_error_0"]["mean"] == pytest.approx(0.31)
    second = probe["proposed_hybrid"]["probe_error_2"]
    assert second["mean"] == pytest.approx(0.05) and second["n"] == 2
    assert second["ci"] == pytest.approx([0.05, 0.05])
    without = report.summarize(
        cases.drop(columns=["probe_error_0", "probe_error_2"]), ["rte"], n_boot=50
    )
    assert {k: v for k, v in summary.items() if k != "probe"} == without
    md = report.markdown_table(summary)
    assert "fixed probe set" in md and "after 2" in md and "0.050 [0.050, 0.050] (2)" in md


def test_each_number_has_its_own_stream():
    """Issue #31: every interval and test draws from a stream named by what it draws, so a pair
    tested twice gets one interval and removing a method moves no other number."""
    cases = study_cases(oracles=("oracle",))
    primary = (("proposed_hybrid", "rte"),)
    summary = report.summarize(cases, ["no_adapt", "rte"], n_boot=50, primary=primary)
    main = summary["tests"]["seen"]["proposed_hybrid_vs_rte"]["actions_per_target"]
    again = summary["primary"]["seen"]["proposed_hybrid_vs_rte"]
    assert again["ci"] == main["ci"] and again["p_value"] == main["p_value"]
    without = report.summarize(
        cases[cases["method"] != "no_adapt"], ["rte"], n_boot=50, primary=primary
    )
    for ts, per_method in without["methods"].items():
        for m, entry in per_method.items():
            assert summary["methods"][ts][m] == entry
    assert without["controls"] == summary["controls"]
    assert without["primary"] == summary["primary"]
    other_seed = report.summarize(cases, ["rte"], n_boot=50, seed=1)
    assert other_seed["methods"]["seen"]["rte"] != summary["methods"]["seen"]["rte"]
