"""The family of deployments (issue #23): draws, random-effects pooling, the config."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from clusterte.robustness import (
    DrawRanges,
    draw_config,
    draw_deployment,
    draw_reality,
    draw_world,
    gap_closure,
    pool_draws,
    random_effects,
    stable_gap,
)
from clusterte.sim.world import JOINT_DAMPING_LIMIT, SimSettings

DESIGN = SimSettings(timestep=1 / 120)
QUICK_GAP = {
    "mass_scale": 1.15,
    "joint_damping": 0.025,
    "servo_gain_scale": 0.8,
    "actuation_delay": 2,
    "link_friction_scale": 0.8,
    "restitution": 0.1,
    "contact_stiffness": 10000.0,
    "contact_damping": 150.0,
}


def test_a_world_is_the_intact_robot_and_distinct_drawn_situations():
    ranges = DrawRanges(n_situations=8, compound_fraction=0.5)
    for k in range(20):
        world = draw_world(np.random.default_rng(k), ranges)
        specs = [c.spec for c in world.conditions]
        assert len(specs) == 8 and specs[0].name == "intact" and specs[0] == type(specs[0])()
        kinds = [s.name.split("_", 1)[1] for s in specs[1:]]
        assert len(set(kinds)) == len(kinds)
        assert all(s.slope_deg == 0 for s in specs)
    singles = draw_world(np.random.default_rng(0), DrawRanges(compound_fraction=0.0))
    compounds = draw_world(np.random.default_rng(0), DrawRanges(compound_fraction=1.0))
    for c in singles.conditions[1:]:
        s = c.spec
        damaged = bool(s.missing_legs or s.blocked_legs or s.shortened_legs) or (
            s.motor_strength != 1.0
        )
        environment = s.friction != 1.0 or s.payload.mass > 0
        assert damaged != environment  # one family
    for c in compounds.conditions[1:]:
        s = c.spec
        assert s.friction != 1.0 or s.payload.mass > 0  # a damage with ice or a payload
        assert "_" in s.name.split("_", 1)[1]


def test_the_gap_scales_every_factors_offset_from_the_design():
    rng = np.random.default_rng(0)
    assert draw_reality(rng, QUICK_GAP, 0.0, 0.5) == {}
    same = draw_reality(np.random.default_rng(0), QUICK_GAP, 1.0, 0.0)
    assert same == pytest.approx({k: float(v) for k, v in QUICK_GAP.items()})
    harsh = draw_reality(np.random.default_rng(0), QUICK_GAP, 1.5, 0.0)
    assert harsh["mass_scale"] == pytest.approx(1.225)
    assert harsh["servo_gain_scale"] == pytest.approx(0.7)
    assert harsh["actuation_delay"] == 3.0 and harsh["joint_damping"] == pytest.approx(0.0375)
    assert harsh["contact_stiffness"] == pytest.approx(10000 / 1.5, rel=1e-4)  # softer


def test_draws_are_fixed_by_seed_and_index_and_valid_configs():
    from clusterte.config import RealityConfig

    a = draw_deployment(5, 3, DrawRanges(), QUICK_GAP, DESIGN)
    b = draw_deployment(5, 3, DrawRanges(), QUICK_GAP, DESIGN)
    assert a.to_json() == b.to_json()
    assert draw_deployment(5, 4, DrawRanges(), QUICK_GAP, DESIGN).to_json() != a.to_json()
    for k in range(10):
        d = draw_deployment(1, k, DrawRanges(gap_scale=(0.4, 1.6)), QUICK_GAP, DESIGN)
        assert 0.4 <= d.gap_scale <= 1.6
        RealityConfig(systematic=d.systematic)  # within every factor's valid range
        assert d.n_robots == 8 * d.robots_per_situation
    data = draw_config(
        {"name": "quick", "fleet": {"n_robots": 42, "agent": "rte"}, "evaluation": {"n_seen": 16}},
        a,
        "robustness-d3",
        {"waves": 1},
        {"n_seen": 4},
    )
    assert data["name"] == "robustness-d3" and data["reality"]["systematic"] == a.systematic
    assert data["fleet"] == {
        "n_robots": a.n_robots,
        "agent": "rte",
        "waves": 1,
        "world": "conditions/world.yaml",
    }
    assert data["evaluation"] == {"n_seen": 4}


def test_a_drawn_gap_is_capped_where_the_simulator_is_stable():
    """Regression: draw 5 of configs/robustness.yaml asked for joint damping 0.0429 N m s/rad,
    above the bound (0.0358 at its mass scale); its robots ran clipped to the bound while its
    spec recorded 0.0429. The draw now records (and runs) the capped value."""
    harsh = {"mass_scale": 1.1947, "joint_damping": 0.042941}
    capped = stable_gap(harsh, DESIGN)
    bound = JOINT_DAMPING_LIMIT * 1.1947 / DESIGN.timestep
    assert capped["joint_damping"] <= bound and bound - capped["joint_damping"] < 1e-6
    assert capped["mass_scale"] == harsh["mass_scale"]
    SimSettings(timestep=DESIGN.timestep, mass_scale=1.1947, joint_damping=capped["joint_damping"])
    mild = {"mass_scale": 1.1, "joint_damping": 0.02}
    assert stable_gap(mild, DESIGN) == mild and stable_gap({}, DESIGN) == {}
    for k in range(40):
        s = draw_deployment(2300, k, DrawRanges(gap_scale=(0.4, 1.6)), QUICK_GAP, DESIGN).systematic
        m = s.get("mass_scale", 1.0)
        assert s.get("joint_damping", 0.0) * DESIGN.timestep <= JOINT_DAMPING_LIMIT * m


def test_random_effects_matches_dersimonian_laird_by_hand():
    y, v = np.array([-0.5, -0.1, -0.9, 0.2]), np.array([0.04, 0.09, 0.05, 0.1])
    w = 1 / v
    fixed = (w * y).sum() / w.sum()
    q = (w * (y - fixed) ** 2).sum()
    tau2 = max(0.0, (q - 3) / (w.sum() - (w**2).sum() / w.sum()))
    ws = 1 / (v + tau2)
    est, se = (ws * y).sum() / ws.sum(), math.sqrt(1 / ws.sum())
    r = random_effects(y, v, interval="normal")
    assert r.tau2 == pytest.approx(tau2) and tau2 > 0
    assert r.estimate == pytest.approx(est) and r.se == pytest.approx(se)
    assert r.ci == pytest.approx((est - 1.96 * se, est + 1.96 * se), abs=1e-3)
    assert r.i2 == pytest.approx((q - 3) / q)
    # Hartung-Knapp: the draws' weighted spread around the estimate, t with k - 1 = 3 df.
    hk = math.sqrt((ws * (y - est) ** 2).sum() / (3 * ws.sum()))
    r = random_effects(y, v)
    assert r.estimate == pytest.approx(est) and r.se == pytest.approx(max(hk, se))
    assert r.ci == pytest.approx((est - 3.182 * r.se, est + 3.182 * r.se), abs=1e-3)
    assert r.p_value == pytest.approx(2 * stats.t.sf(abs(est) / r.se, 3))
    homogeneous = random_effects([0.3, 0.3, 0.3], [0.01, 0.02, 0.04])
    assert homogeneous.tau2 == 0 and homogeneous.estimate == pytest.approx(0.3)
    # draws that agree better than their variances say: never narrower than DerSimonian-Laird
    assert homogeneous.se == pytest.approx(math.sqrt(1 / (1 / 0.01 + 1 / 0.02 + 1 / 0.04)))
    assert random_effects([1.0], [0.25]).p_value == pytest.approx(0.0455, abs=1e-4)
    for bad in (([], []), ([1.0], [0.0]), ([1.0, 2.0], [0.1]), ([math.nan], [0.1])):
        with pytest.raises(ValueError):
            random_effects(*bad)


def _test(diff, sd=1.0, n=16):
    return {"mean_difference": diff, "sd_difference": sd, "n_pairs": n}


def test_pooling_draws_and_the_gap_closure():
    draws = [
        {"primary": {"seen": {"oracle_vs_rte": _test(-1.0), "proposed_vs_rte": _test(-0.5)}}},
        {"primary": {"seen": {"oracle_vs_rte": _test(-1.2), "proposed_vs_rte": _test(-0.7)}}},
        {"primary": {"seen": {"oracle_vs_rte": _test(-0.8)}}},  # proposed missing in this draw
    ]
    pooled = pool_draws(draws, [("oracle", "rte"), ("proposed", "rte")])
    assert pooled["oracle_vs_rte"]["estimate"] == pytest.approx(-1.0)
    assert pooled["oracle_vs_rte"]["n_draws"] == 3
    assert pooled["proposed_vs_rte"]["per_draw"] == [-0.5, -0.7, None]
    assert pooled["proposed_vs_rte"]["n_draws"] == 2
    assert pooled["proposed_vs_rte"]["gap_closure"] == pytest.approx(0.6)
    assert pooled["oracle_vs_rte"]["gap_closure"] == pytest.approx(1.0)
    means = {"rte": {"actions_per_target": 5.0}, "oracle": {"actions_per_target": 4.0}}
    assert gap_closure({**means, "m": {"actions_per_target": 4.25}}, "m") == pytest.approx(0.75)
    means["oracle"]["actions_per_target"] = 5.5  # no positive control: no closure
    assert gap_closure({**means, "m": {"actions_per_target": 4.25}}, "m") is None


def test_a_robustness_config_is_checked_against_its_base(tmp_path, repo):
    from clusterte.config import load_robustness_config
    from clusterte.sim.conditions import ConfigFileError

    cfg = load_robustness_config(repo / "configs" / "robustness.yaml")
    assert cfg.base_path() == repo / "configs" / "quick.yaml" and cfg.draws >= 6

    def write(text):
        path = tmp_path / "r.yaml"
        path.write_text(f"name: r\nbase: {repo / 'configs' / 'smoke.yaml'}\n" + text)
        return path

    with pytest.raises(ConfigFileError, match="oracle:rte"):
        load_robustness_config(write('comparisons: ["proposed:rte"]\n'))
    with pytest.raises(ConfigFileError, match="'aprol' is not among"):
        load_robustness_config(write('comparisons: ["oracle:rte", "aprol:rte"]\n'))
    with pytest.raises(ConfigFileError, match="robots_per_situation"):
        load_robustness_config(write("ranges: {robots_per_situation: []}\n"))
    with pytest.raises(ConfigFileError, match="n_seen"):
        load_robustness_config(write("evaluation: {n_seen: -1}\n"))
    missing = tmp_path / "m.yaml"
    missing.write_text("name: r\nbase: nowhere.yaml\n")
    with pytest.raises(ConfigFileError, match="not found"):
        load_robustness_config(missing)


def test_situation_diagnostics_says_how_much_of_the_gap_each_situation_closed():
    import pandas as pd

    from clusterte.report import situation_diagnostics

    apt = {  # case -> (situation, rte, proposed, oracle)
        "seen-0": ("ice", 6.0, 5.0, 4.0),
        "seen-1": ("ice", 6.0, 4.0, 4.0),
        "seen-2": ("leg", 5.0, 5.0, 5.0),  # the oracle does not beat rte: no closure
    }
    cases = pd.DataFrame(
        [
            {
                "method": m,
                "case": case,
                "condition": sit,
                "test_set": "seen",
                "fleet_fraction": 1.0,
                "actions_per_target": v,
                "probe_error_0": {"rte": 0.2, "proposed": 0.1, "oracle": 0.0}[m],
                "probe_error_10": 0.05,
            }
            for case, (sit, *values) in apt.items()
            for m, v in zip(("rte", "proposed", "oracle"), values, strict=True)
        ]
    )
    actions = pd.DataFrame(
        [
            {
                "method": "proposed",
                "case": case,
                "condition": apt[case][0],
                "test_set": "seen",
                "fleet_fraction": 1.0,
                "step": step,
                "top_weight": 0.5 if step == 0 else 0.9,
            }
            for case in apt
            for step in range(20)
        ]
    )
    fleet_steps = pd.DataFrame(
        {
            "robot_id": ["r1"] * 3 + ["r2"] * 2 + ["r3"],
            "experience_id": ["r1-e"] * 3 + ["r2-e"] * 2 + ["r3-e"],
            "policy_id": [1, 1, 2, 3, 4, 5],
        }
    )
    truth = pd.DataFrame({"robot_id": ["r1", "r2", "r3"], "situation": ["ice", "ice", "leg"]})
    d = situation_diagnostics(cases, actions, fleet_steps, truth, methods=("proposed",))
    ice = d.set_index("situation").loc["ice"]
    assert ice["cases"] == 2 and ice["fleet_robots"] == 2
    assert ice["fleet_actions_per_robot"] == 2.5 and ice["fleet_policies_per_robot"] == 2.0
    assert ice["gap_closure"] == pytest.approx((6.0 - 4.5) / (6.0 - 4.0))
    assert ice["prior_error"] == 0.1 and ice["prior_error_reference"] == 0.2
    assert ice["top_weight_0"] == 0.5 and ice["top_weight_5"] == 0.9
    assert np.isnan(d.set_index("situation").loc["leg", "gap_closure"])
