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
) -> list[dict]:
    """Rows of one episode; ``plan`` is [(n_actions, reached_on_last), ...] per started target."""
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
            x += progress
            step += 1
    return rows


def study(n_seen: int = 4, n_novel: int = 2, seed: int = 0) -> pd.DataFrame:
    """Several methods on shared cases, a reference per case, and a proposed collab run."""
    rng = np.random.default_rng(seed)
    rows = []
    cases = [(f"seen-{k:03d}", "seen") for k in range(n_seen)]
    cases += [(f"novel-00-{s}", "novel") for s in range(n_novel)]
    for case, ts in cases:
        j = int(rng.integers(0, 2))
        rows += episode("no_adapt", case, [(5, False)] * 3, ts, progress=0.02, err=0.2)
        rows += episode("rte", case, [(4, True), (3 + j, True), (5, False)], ts, progress=0.06)
        rows += episode("proposed", case, [(2, True), (2 + j, True), (3, True)], ts, progress=0.1)
        rows += episode("no_adapt", case, [(2, True)] * 3, "reference", progress=0.12)
        if ts == "seen":
            rows += episode("proposed", case, [(3, True), (4, True), (5, False)], ts, "0.50")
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
        + episode("proposed", "c1", plan, progress=0.04)
        + episode("rte", "c2", plan, progress=0.08)  # no reference for c2
    )
    cap = report.capability_recovered(report.episode_metrics(actions, N_TARGETS, MAX_ACTIONS))
    get = cap.set_index(["test_set", "method", "case"])["capability_recovered"]
    assert get[("seen", "rte", "c1")] == pytest.approx(1.0)
    assert get[("seen", "proposed", "c1")] == pytest.approx(0.5)
    assert math.isnan(get[("seen", "rte", "c2")])
    assert math.isnan(get[("reference", "no_adapt", "c1")])


# ---- statistics --------------------------------------------------------------------------------
def synthetic_episodes(n_cases: int, shift: float, seed: int = 0) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    rows = []
    for k in range(n_cases):
        base = rng.uniform(3, 6)
        for m, v in (("proposed", base - shift + rng.normal(0, 0.3)), ("rte", base)):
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
    t = report.paired_test(eps, "actions_per_target", "proposed", "rte", "seen")
    assert t["n_pairs"] == 20
    assert t["p_value"] < 0.05
    assert t["significant"] is True
    assert t["mean_difference"] < 0
    assert t["ci"][0] <= t["mean_difference"] <= t["ci"][1]
    assert t["ci"][1] < 0
    assert t["better"] == "proposed"  # lower actions per target is better
    json.dumps(t, allow_nan=False)


def test_paired_test_identical_methods_gives_p_one():
    eps = synthetic_episodes(20, shift=1.5)
    t = report.paired_test(eps, "success_rate", "proposed", "rte", "seen")
    assert t["p_value"] == 1.0
    assert t["all_zero"] is True
    assert t["test"] == "all differences zero"
    assert t["mean_difference"] == 0.0
    assert t["better"] == "tie"
    assert t["significant"] is False


def test_paired_test_direction_for_higher_is_better():
    eps = synthetic_episodes(20, shift=1.5)
    eps["success_rate"] = -eps["actions_per_target"]
    t = report.paired_test(eps, "success_rate", "proposed", "rte", "seen")
    assert t["mean_difference"] > 0 and t["better"] == "proposed"


def test_paired_test_pairs_only_shared_cases_and_main_fraction():
    eps = synthetic_episodes(10, shift=1.0)
    eps = eps[~((eps["method"] == "rte") & (eps["case"] == "seen-000"))]
    extra = eps[eps["method"] == "proposed"].assign(fleet_fraction="0.50", actions_per_target=99.0)
    t = report.paired_test(pd.concat([eps, extra]), "actions_per_target", "proposed", "rte", "seen")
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
    assert list(seen) == ["no_adapt", "rte", "proposed"]
    assert seen["proposed"]["n"] == 4  # the 0.50-fraction episodes are excluded
    assert seen["proposed"]["actions_per_target"] < seen["rte"]["actions_per_target"]
    lo, hi = seen["rte"]["actions_per_target_ci"]
    assert lo <= seen["rte"]["actions_per_target"] <= hi
    assert seen["proposed"]["capability_recovered_n"] == 3
    assert summary["methods"]["reference"]["no_adapt"]["capability_recovered"] is None
    assert set(summary["tests"]) == {"seen", "novel"}
    tests = summary["tests"]["seen"]
    assert set(tests) == {"proposed_vs_no_adapt", "proposed_vs_rte"}
    assert set(tests["proposed_vs_rte"]) == {
        "actions_per_target",
        "success_rate",
        "capability_recovered",
    }
    assert tests["proposed_vs_rte"]["actions_per_target"]["n_pairs"] == 4
    assert tests["proposed_vs_rte"]["capability_recovered"]["n_pairs"] == 3
    # summarize also works on raw episode metrics (computes capability itself)
    raw = report.episode_metrics(actions, N_TARGETS, MAX_ACTIONS)
    json.dumps(report.summarize(raw, ["rte"], n_boot=50), allow_nan=False)


def test_markdown_contains_every_method():
    actions = study()
    eps = report.capability_recovered(report.episode_metrics(actions, N_TARGETS, MAX_ACTIONS))
    md = report.markdown_table(report.summarize(eps, ["no_adapt", "rte"], n_boot=100))
    for name in ("no_adapt", "rte", "proposed", "proposed_vs_rte", "seen", "novel"):
        assert name in md
    assert "Wilcoxon" in md


# ---- per-index error and plots -----------------------------------------------------------------
def test_prediction_error_by_index():
    actions = study(n_seen=2, n_novel=0)
    err = report.prediction_error_by_index(actions)
    assert list(err.columns) == ["method", "test_set", "action_index", "error", "n"]
    na = err[(err["method"] == "no_adapt") & (err["test_set"] == "seen")]
    assert np.allclose(na["error"], 0.2)
    first = err[(err["method"] == "proposed") & (err["action_index"] == 0)].iloc[0]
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
        report.plot_collab_curve(eps[eps["method"].isin(["proposed", "rte"])], n_boot=100),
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
    assert report.METHOD_ORDER[0] == "no_adapt" and "proposed" in report.METHOD_ORDER
