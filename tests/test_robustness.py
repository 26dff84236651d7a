"""The family of deployments (issue #23): draws, random-effects pooling, the config."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
import yaml
from scipy import stats

from clusterte.robustness import (
    ClosureData,
    DrawRanges,
    closure_data,
    deployment_seed,
    draw_config,
    draw_deployment,
    draw_gap_closure,
    draw_reality,
    draw_world,
    fieller_interval,
    gap_closure,
    pool_draws,
    pooled_gap_closure,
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
        assert len(d.robots_by_situation) == 8 and set(d.robots_by_situation) <= {3, 4, 6, 8}
        assert d.n_robots == sum(d.robots_by_situation) == 8 * d.robots_per_situation
    data = draw_config(
        {
            "name": "quick",
            "seed": 0,
            "fleet": {"n_robots": 42, "agent": "rte"},
            "evaluation": {"n_seen": 16},
        },
        a,
        "robustness-d3",
        {"waves": 1},
        {"n_seen": 4},
    )
    assert data["name"] == "robustness-d3" and data["reality"]["systematic"] == a.systematic
    assert data["seed"] == 0 and data["deployment_seed"] == a.seed == deployment_seed(5, 3)
    assert data["fleet"] == {
        "n_robots": a.n_robots,
        "agent": "rte",
        "waves": 1,
        "world": "conditions/world.yaml",
        "robots_per_situation": a.situation_counts(),
    }
    assert list(a.situation_counts()) == [c.spec.name for c in a.world.conditions]
    assert data["evaluation"] == {"n_seen": 4}
    assert "clustering" not in data  # no override: the base's section (none here) as it is
    nested = draw_config(
        {"clustering": {"sweeps": 8, "finetune": {"enabled": True, "iterations": 3}}},
        a,
        "robustness-d3",
        {},
        {},
        {"finetune": {"enabled": False}},
    )
    assert nested["clustering"] == {"sweeps": 8, "finetune": {"enabled": False, "iterations": 3}}
    spec = a.to_json()
    assert spec["seed"] == a.seed and spec["robots_by_situation"] == list(a.robots_by_situation)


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
    # without the draws' cases: the ratio of the pooled estimates, no interval
    assert pooled["proposed_vs_rte"]["gap_closure"] == pytest.approx(0.6)
    assert pooled["proposed_vs_rte"]["gap_closure_ci"] is None
    assert pooled["oracle_vs_rte"]["gap_closure"] == pytest.approx(1.0)
    p = [pooled[n]["p_value"] for n in ("oracle_vs_rte", "proposed_vs_rte")]
    holm = sorted([min(1.0, 2 * min(p)), min(1.0, max(2 * min(p), max(p)))])
    assert sorted(pooled[n]["p_holm"] for n in pooled) == pytest.approx(holm)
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
    # a dose-response method whose model part the base's clustering does not fit
    base = yaml.safe_load((repo / "configs" / "smoke.yaml").read_text())
    base["clustering"]["finetune"] = {"enabled": False}
    base["evaluation"]["methods"] = ["rte", "proposed_hybrid", "oracle"]
    (tmp_path / "base.yaml").write_text(yaml.safe_dump(base))
    (tmp_path / "conditions").symlink_to(repo / "configs" / "conditions")
    no_ft = tmp_path / "no_ft.yaml"
    no_ft.write_text("name: r\nbase: base.yaml\ndensity: {levels: [1], methods: [proposed_ft]}\n")
    with pytest.raises(
        ConfigFileError, match="density.methods has proposed_ft: set clustering.finetune"
    ):
        load_robustness_config(no_ft)
    # ... and one that the study's own clustering override stops fitting
    off = "clustering: {finetune: {enabled: false}}\n"
    with pytest.raises(ConfigFileError, match="evaluation.methods has proposed_ft: set clust"):
        load_robustness_config(write(off))  # smoke's methods read the fine-tuned basis
    off += "evaluation: {methods: [rte, proposed_hybrid, oracle]}\n"
    assert load_robustness_config(write(off)).clustering == {"finetune": {"enabled": False}}
    with pytest.raises(ConfigFileError, match="density.methods has proposed_ft: set clust"):
        load_robustness_config(write(off + "density: {levels: [1], methods: [proposed_ft]}\n"))
    no_cal = "clustering: {finetune: {enabled: false}, subclusters: {calibration: false}}\n"
    no_cal += "evaluation: {methods: [rte, proposed_hybrid, oracle]}\n"
    with pytest.raises(
        ConfigFileError,
        match="density.methods has proposed_cal: set clustering.subclusters.calibration "
        r"\(in this file's clustering override",
    ):
        load_robustness_config(write(no_cal + "density: {levels: [1], methods: [proposed_cal]}\n"))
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


# Issue #30: independent draws (each its own deployment seed, per-situation fleet counts) and
# honest summaries (Fieller intervals of the gap closure, Holm over the pooled family).


def test_each_draw_has_its_own_deployment_seed():
    seeds = [deployment_seed(2300, k) for k in range(100)]
    assert len(set(seeds)) == 100 and all(0 <= s < 2**31 for s in seeds)
    assert seeds == [deployment_seed(2300, k) for k in range(100)]  # fixed by seed and index
    assert deployment_seed(2301, 0) != seeds[0]
    draws = [draw_deployment(2300, k, DrawRanges(), QUICK_GAP, DESIGN) for k in range(12)]
    assert [d.seed for d in draws] == seeds[:12]
    # fleet density varies within a world: most draws' situations do not all share one count
    assert sum(len(set(d.robots_by_situation)) > 1 for d in draws) >= 10


def _draw_configs(tmp_path, repo, indices):
    """The experiment configs of draws ``indices`` of configs/robustness.yaml (written as the
    study writes them, not run)."""
    from clusterte.config import load_config, load_robustness_config
    from clusterte.sim.conditions import read_yaml
    from flows.robustness import write_draw

    rcfg = load_robustness_config(repo / "configs" / "robustness.yaml")
    base_path = rcfg.base_path()
    base = load_config(base_path)
    out = []
    for k in indices:
        dep = draw_deployment(
            rcfg.seed, k, rcfg.ranges.ranges(), base.reality.systematic, base.sim.settings()
        )
        path = write_draw(
            base_path,
            read_yaml(base_path),
            dep,
            f"r-d{k}",
            rcfg.fleet,
            {**rcfg.evaluation, "primary": list(rcfg.comparisons)},
            tmp_path / f"draw-{k}",
        )
        out.append((dep, load_config(path)))
    return base, out


def _case_targets(cfg, cases):
    from clusterte.cases import CaseSetup, case_jobs
    from clusterte.fleet import TaskSettings, robot_task

    setup = CaseSetup(["rte"], "ctx", cfg.sim.settings(), TaskSettings.from_config(cfg.arena), {})
    return [robot_task(case_jobs(c, setup, {})[0]).targets for c in cases.itertuples()]


def test_two_draws_share_no_test_cases_targets_or_fleet_robots(tmp_path, repo):
    from clusterte.cases import sample_test_cases
    from clusterte.fleet import TaskSettings, fleet_jobs, robot_task
    from flows.fleet import fleet_situations

    base, draws = _draw_configs(tmp_path, repo, [0, 1, 2])
    sequences, targets, case_seeds, robot_seeds = [], [], [], []
    for dep, cfg in draws:
        # the design-time stages stay the base's; the deployment stages get the draw's seed
        assert cfg.seed == base.seed and cfg.deployment_stage_seed == dep.seed != base.seed
        for section in ("repertoire", "conditions", "basis", "sim"):
            assert cfg.section_hash(section) == base.section_hash(section)
        ev = cfg.evaluation
        cases = sample_test_cases(
            cfg.world_distribution(), [], ev.n_seen, ev.novel_seeds, cfg.deployment_stage_seed
        )
        names = cfg.world_distribution().names
        sequences.append([names.index(c) for c in cases["condition"]])
        targets.append(_case_targets(cfg, cases))
        case_seeds.append(set(cases["seed"]))
        truth = fleet_situations(cfg, cfg.fleet.n_robots)
        task = TaskSettings.from_config(cfg.arena)
        jobs = fleet_jobs(
            truth, "rte", "ctx", cfg.sim.settings(), task, {}, cfg.deployment_stage_seed, "w"
        )
        robot_seeds.append({j.seed for j in jobs})
        targets[-1] += [robot_task(j).targets for j in jobs]
    for i in range(len(draws)):
        for j in range(i + 1, len(draws)):
            assert sequences[i] != sequences[j]
            assert not case_seeds[i] & case_seeds[j] and not robot_seeds[i] & robot_seeds[j]
            assert not any(np.array_equal(a, b) for a in targets[i] for b in targets[j])
    # the base config (no deployment seed) keeps its own cases: seeded by `seed`
    assert base.deployment_stage_seed == base.seed


def test_the_fleet_has_exactly_each_situations_drawn_robots(tmp_path, repo):
    from clusterte.fleet_counts import assign_situations
    from flows.fleet import fleet_situations

    _, draws = _draw_configs(tmp_path, repo, [0, 1])
    for dep, cfg in draws:
        counts = dep.situation_counts()
        assert cfg.fleet.robots_per_situation == counts
        assert cfg.fleet.n_robots == sum(counts.values())
        truth = fleet_situations(cfg, cfg.fleet.n_robots)
        assert truth["situation"].value_counts().to_dict() == {k: v for k, v in counts.items() if v}
        assert list(truth["robot_id"]) == [f"robot-{k:05d}" for k in range(len(truth))]
        # the jittered specs are drawn per robot; a wave is a slice of the whole assignment
        world, seed = cfg.world_distribution(), cfg.deployment_stage_seed
        wave = assign_situations(world, counts, 5, seed, start=7)
        pd.testing.assert_frame_equal(wave, truth.iloc[7:12].reset_index(drop=True))
    with pytest.raises(ValueError, match="outside a fleet"):
        assign_situations(world, counts, 2, seed, start=cfg.fleet.n_robots - 1)
    with pytest.raises(ValueError, match="not in the world"):
        assign_situations(world, {"nowhere": 2}, 2, seed)


def test_a_fleet_count_must_name_the_worlds_situations_and_sum_to_the_fleet(tmp_path, repo):
    from clusterte.config import load_config
    from clusterte.sim.conditions import ConfigFileError

    _, [(dep, cfg)] = _draw_configs(tmp_path, repo, [0])
    path = tmp_path / "draw-0" / "config.yaml"
    data = yaml.safe_load(path.read_text())
    counts = dep.situation_counts()
    bad = dict(data, fleet={**data["fleet"], "robots_per_situation": {**counts, "intact": 0}})
    path.write_text(yaml.safe_dump(bad))
    with pytest.raises(ConfigFileError, match="sums to"):
        load_config(path)
    moved = {("nowhere" if k == "intact" else k): v for k, v in counts.items()}
    path.write_text(
        yaml.safe_dump(dict(data, fleet={**data["fleet"], "robots_per_situation": moved}))
    )
    with pytest.raises(ConfigFileError, match="nowhere"):
        load_config(path)


def _old_section_hash(cfg, *sections):
    """ExperimentConfig.section_hash as it was before the keys of issue #30 existed."""
    import hashlib
    import json

    dumped = cfg.model_dump(mode="json")
    dumped.pop("deployment_seed")
    dumped["fleet"].pop("robots_per_situation")
    if dumped["conditions"].get("library") is None:
        dumped["conditions"].pop("library", None)
    data = {s: dumped[s] for s in sections}
    for s, key in (("conditions", "distribution"), ("fleet", "world"), ("evaluation", "novel")):
        if s in sections and data[s].get(key):
            path = cfg.resolve(data[s][key])
            data[s][key + "_content"] = path.read_text() if path.is_file() else None
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:16]


def test_configs_without_a_deployment_seed_keep_their_stage_keys(repo):
    from clusterte.config import ExperimentConfig, load_config
    from flows.fleet import fleet_experiment

    fleet = ("seed", "sim", "reality", "arena", "mcts", "fleet")
    evaluation = ("seed", "sim", "conditions", "reality", "arena", "mcts", "evaluation")
    every = tuple(ExperimentConfig.model_fields.keys() - {"source", "deployment_seed"})
    for name in ("smoke", "quick", "study", "ablation"):
        cfg = load_config(repo / "configs" / f"{name}.yaml")
        assert cfg.deployment_seed is None and cfg.deployment_stage_seed == cfg.seed
        assert fleet_experiment(cfg) == _old_section_hash(cfg, *fleet)
        assert cfg.section_hash("deployment_seed", *evaluation) == _old_section_hash(
            cfg, *evaluation
        )
        assert cfg.section_hash("deployment_seed", *every) == _old_section_hash(cfg, *every)
        seeded = cfg.model_copy(update={"deployment_seed": 7})
        assert seeded.deployment_stage_seed == 7 and seeded.seed == cfg.seed
        assert fleet_experiment(seeded) != fleet_experiment(cfg)
        assert seeded.section_hash("deployment_seed", *evaluation) != cfg.section_hash(
            "deployment_seed", *evaluation
        )


def _synthetic_cases(rng, n, method_gap, oracle_gap, noise=1.0):
    """Case rows of rte, a method and the oracle, with rte's per-case value shared."""
    rte = 6.0 + rng.normal(0, 1.0, n)
    rows = []
    for i in range(n):
        values = {
            "rte": rte[i],
            "m": rte[i] + method_gap + rng.normal(0, noise),
            "oracle": rte[i] + oracle_gap + rng.normal(0, noise),
        }
        for method, v in values.items():
            rows.append(
                {
                    "method": method,
                    "case": f"seen-{i:03d}",
                    "test_set": "seen",
                    "fleet_fraction": 1.0,
                    "actions_per_target": v,
                }
            )
    return pd.DataFrame(rows)


def test_closure_data_pairs_the_cases_and_keeps_the_covariance():
    rng = np.random.default_rng(0)
    cases = _synthetic_cases(rng, 20, -0.5, -1.0)
    cases.loc[(cases["method"] == "m") & (cases["case"] == "seen-003"), "actions_per_target"] = (
        np.nan
    )
    other = cases.assign(test_set="novel", actions_per_target=0.0)
    lower = cases.assign(fleet_fraction=0.5, actions_per_target=0.0)
    data = closure_data(pd.concat([cases, other, lower]), "m")
    wide = cases.pivot(index="case", columns="method", values="actions_per_target").dropna()
    dm, do = (wide["m"] - wide["rte"]).to_numpy(), (wide["oracle"] - wide["rte"]).to_numpy()
    assert data.n_cases == 19
    assert data.method_difference == pytest.approx(dm.mean())
    assert data.oracle_difference == pytest.approx(do.mean())
    cov = np.cov(dm, do, ddof=1) / 19
    assert (data.var_method, data.covariance, data.var_oracle) == pytest.approx(
        (cov[0, 0], cov[0, 1], cov[1, 1])
    )
    assert data.covariance != pytest.approx(0.0, abs=1e-4)
    assert closure_data(cases, "missing") is None
    assert closure_data(cases[cases["case"] == "seen-000"], "m") is None


def test_the_draws_fieller_interval_is_where_a_t_test_does_not_reject():
    """Fieller's set: the closures theta for which a one-sample t test of the per-case
    (method - rte) - theta (oracle - rte) does not reject 0 at 5 %."""
    rng = np.random.default_rng(1)
    cases = _synthetic_cases(rng, 16, -0.45, -1.1, noise=0.8)
    data = closure_data(cases, "m")
    wide = cases.pivot(index="case", columns="method", values="actions_per_target")
    dm, do = (wide["m"] - wide["rte"]).to_numpy(), (wide["oracle"] - wide["rte"]).to_numpy()
    g = draw_gap_closure(data)
    assert g.estimate == pytest.approx(dm.mean() / do.mean())
    lo, hi = g.ci
    assert lo < g.estimate < hi
    for edge in (lo, hi):  # the t test sits exactly at 5 % on the edges
        assert stats.ttest_1samp(dm - edge * do, 0.0).pvalue == pytest.approx(0.05, abs=1e-6)
    grid = np.linspace(lo - 1.0, hi + 1.0, 2001)
    kept = [t for t in grid if stats.ttest_1samp(dm - t * do, 0.0).pvalue >= 0.05]
    step = grid[1] - grid[0]
    assert min(kept) == pytest.approx(lo, abs=step) and max(kept) == pytest.approx(hi, abs=step)
    # a control that is not significant: the set is unbounded, no interval
    weak = ClosureData(-0.2, -0.3, 0.04, 0.04, 0.01, 10)  # oracle - rte: t = 1.5 < t_9
    w = draw_gap_closure(weak)
    assert w.estimate == pytest.approx(2 / 3) and w.ci is None
    assert draw_gap_closure(None).estimate is None
    no_control = ClosureData(-0.2, 0.3, 0.01, 0.01, 0.0, 10)
    assert draw_gap_closure(no_control).to_json() == {"gap_closure": None, "gap_closure_ci": None}
    # the closed form against the quadratic written out
    a, b, vaa, vbb, vab, q = -0.4, -1.0, 0.02, 0.03, 0.01, 2.1
    lo, hi = fieller_interval(a, b, vaa, vbb, vab, q)
    for t in (lo, hi):
        assert (a - t * b) ** 2 == pytest.approx(q**2 * (vaa - 2 * t * vab + t**2 * vbb))
    assert fieller_interval(a, b, vaa, 0.3, vab, q) is None  # b**2 < q**2 v_bb


def _draws(seed, k, method_gap=-0.5, oracle_gap=-1.0, spread=0.2):
    rng = np.random.default_rng(seed)
    return [
        closure_data(_synthetic_cases(rng, 16, method_gap + rng.normal(0, spread), oracle_gap), "m")
        for _ in range(k)
    ]


def test_the_pooled_fieller_set_is_where_random_effects_do_not_reject():
    draws = _draws(3, 6)
    g = pooled_gap_closure(draws)
    q = stats.t.ppf(0.975, 5)

    def statistic(theta):
        values, variances = zip(*(d.combination(theta) for d in draws), strict=True)
        r = random_effects(values, variances)
        return r.estimate, abs(r.estimate) / r.se

    assert statistic(g.estimate)[0] == pytest.approx(0.0, abs=1e-9)
    lo, hi = g.ci
    assert lo < g.estimate < hi
    assert statistic(lo)[1] == pytest.approx(q, abs=1e-6)
    assert statistic(hi)[1] == pytest.approx(q, abs=1e-6)
    grid = np.linspace(lo - 0.5, hi + 0.5, 1001)
    kept = grid[[statistic(t)[1] <= q for t in grid]]
    step = grid[1] - grid[0]
    assert kept.min() == pytest.approx(lo, abs=step) and kept.max() == pytest.approx(hi, abs=step)
    assert np.all(np.diff(kept) < 1.5 * step)  # one piece
    # near the ratio of the pooled estimates, not equal to it (the weights move with theta)
    m = random_effects([d.method_difference for d in draws], [d.var_method for d in draws])
    o = random_effects([d.oracle_difference for d in draws], [d.var_oracle for d in draws])
    assert g.estimate == pytest.approx(m.estimate / o.estimate, abs=0.1)
    # a pooled control that is not significant: unbounded, no interval
    weak = _draws(4, 3, method_gap=-0.1, oracle_gap=-0.15, spread=0.0)
    assert pooled_gap_closure(weak).ci is None
    assert pooled_gap_closure([None]).estimate is None


def test_pooling_with_the_draws_cases_gives_fieller_closures_and_holm():
    draws = _draws(5, 4)
    summaries = [
        {
            "primary": {
                "seen": {
                    "oracle_vs_rte": _test(d.oracle_difference, math.sqrt(d.var_oracle * 16)),
                    "m_vs_rte": _test(d.method_difference, math.sqrt(d.var_method * 16)),
                    "m_vs_oracle": _test(d.method_difference - d.oracle_difference),
                }
            }
        }
        for d in draws
    ]
    pairs = [("oracle", "rte"), ("m", "rte"), ("m", "oracle")]
    pooled = pool_draws(summaries, pairs, closures=[{"m": d} for d in draws])
    expected = pooled_gap_closure(draws)
    e = pooled["m_vs_rte"]
    assert e["gap_closure"] == pytest.approx(expected.estimate)
    assert e["gap_closure_ci"] == pytest.approx(list(expected.ci))
    assert e["per_draw_gap_closure"] == pytest.approx(
        [d.method_difference / d.oracle_difference for d in draws]
    )
    for d, ci in zip(draws, e["per_draw_gap_closure_ci"], strict=True):
        own = draw_gap_closure(d).ci
        assert ci == (None if own is None else pytest.approx(list(own)))
    assert any(ci is not None for ci in e["per_draw_gap_closure_ci"])
    assert pooled["oracle_vs_rte"]["gap_closure_ci"] == [1.0, 1.0]
    assert pooled["m_vs_oracle"]["gap_closure"] is None
    assert pooled["m_vs_oracle"]["gap_closure_ci"] is None
    p = np.array([pooled[f"{a}_vs_{b}"]["p_value"] for a, b in pairs])
    order = np.argsort(p)
    adjusted = np.maximum.accumulate(np.minimum(1.0, (3 - np.arange(3)) * p[order]))
    holm = np.empty(3)
    holm[order] = adjusted
    assert [pooled[f"{a}_vs_{b}"]["p_holm"] for a, b in pairs] == pytest.approx(list(holm))


def test_the_diagnostics_table_counts_only_situations_with_a_closure(tmp_path):
    from flows.robustness import diagnostics_markdown, markdown, publish

    diag = pd.DataFrame(
        {
            "draw": [0, 0, 1, 1],
            "situation": ["a", "b", "a", "c"],
            "method": ["proposed"] * 4,
            "fleet_robots": [3, 3, 2, 8],
            "gap_closure": [0.5, np.nan, 0.1, 0.9],
            "prior_error": [0.1, 9.0, 0.3, 0.2],
            "prior_error_reference": [0.2] * 4,
            "top_weight_5": [0.9] * 4,
        }
    )
    lines = diagnostics_markdown(diag)
    row = next(line for line in lines if line.startswith("| proposed | 1-3 |"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[2] == "2" and cells[3] == "+0.30" and cells[4] == "0.200"
    assert any("proposed 1 of 4" in line for line in lines)
    dep = draw_deployment(2300, 0, DrawRanges(), QUICK_GAP, DESIGN)
    summary = {
        "draws": [
            {
                "spec": dep.to_json(),
                "reality_gap": {"intact_prediction_error": 0.1},
                "primary": {"seen": {"oracle_vs_rte": {"mean_difference": -1.0, "p_value": 0.01}}},
                "gap_closure": {"proposed": 0.4},
                "gap_closure_ci": {"proposed": [0.1, 0.7]},
            }
        ],
        "pooled": {
            "proposed_vs_rte": {
                **random_effects([-0.4], [0.01]).to_json(),
                "per_draw": [-0.4],
                "p_holm": 0.02,
                "gap_closure": 0.4,
                "gap_closure_ci": None,
            }
        },
    }
    text = markdown(summary)
    assert "+0.40 [+0.10, +0.70]" in text and "+0.40 [unbounded]" in text
    assert "| 0.020 |" in text and str(dep.seed) in text
    out = tmp_path / "study"
    out.mkdir()
    for name in ("summary.json", "results.md", "forest.png", "gap_closure.png"):
        (out / name).write_text(name)
    diag.to_parquet(out / "diagnostics.parquet")
    committed = tmp_path / "committed"
    committed.mkdir()
    written = publish(out, "robustness", committed)
    assert {p.name for p in written} == {
        "robustness-summary.json",
        "robustness-results.md",
        "robustness_forest.png",
        "robustness_gap_closure.png",
        "robustness-diagnostics.parquet",
    }
    pd.testing.assert_frame_equal(
        pd.read_parquet(committed / "robustness-diagnostics.parquet"), diag
    )


def test_a_draws_calibration_entry_and_its_table():
    from clusterte.robustness import calibration_entry
    from flows.robustness import markdown

    table = [
        {"tau_scale": t, "temper": b, "log_score": t - b, "n_experiences": 9, "n_steps": 90}
        for t in (0.0, 1.0)
        for b in (1.0, 0.5)
    ]
    cal = {"between_var": [0.0, 0.1, 0.2], "tau_scale": 1.0, "temper": 0.5, "table": table}
    entry = calibration_entry(cal)
    assert entry["log_score"] == 0.5 and entry["log_score_uncalibrated"] == -1.0
    assert entry["n_experiences"] == 9 and calibration_entry(None) is None
    spec = {"index": 0, "seed": 1, "gap_scale": 1.0, "situations": ["intact"],
            "robots_per_situation": 3}  # fmt: skip
    draw = {"spec": spec, "primary": {}, "reality_gap": {"intact_prediction_error": None},
            "gap_closure": {}, "calibration": entry}  # fmt: skip
    text = markdown({"draws": [draw], "pooled": {}})
    assert "| 0 | 1 | 0.5 | 0.500 | -1.000 | 9 (90) | 0, 0.1, 0.2 |" in text
