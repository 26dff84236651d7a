"""Experiment configs: the shipped ones load; bad ones name the file and the key."""

from __future__ import annotations

import pytest
import yaml

from clusterte.config import load_config
from clusterte.sim.conditions import ConfigFileError


@pytest.mark.parametrize("name", ["smoke", "quick", "study", "ablation", "paper"])
def test_shipped_configs_load(repo, name):
    cfg = load_config(repo / "configs" / f"{name}.yaml")
    assert cfg.name == name
    assert cfg.evaluation_distribution().conditions and cfg.world_distribution().conditions


def test_paper_config_has_seed_scale(repo):
    cfg = load_config(repo / "configs/paper.yaml")
    assert cfg.repertoire.niches == 2000 and cfg.conditions.n_conditions == 64


@pytest.mark.parametrize(
    "patch, key",
    [
        ({"repertoire": {"niches": "many"}}, "repertoire.niches"),
        ({"repertoire": {"nichez": 10}}, "repertoire.nichez"),
        ({"sim": {"timestep": 1.0}}, "sim.timestep"),
        ({"clustering": {"sweeps": 2, "burn_in": 5}}, "clustering"),
        ({"evaluation": {"methods": ["rte", "magic"]}}, "evaluation.methods"),
        ({"workers": 0}, "workers"),
    ],
)
def test_bad_config_names_file_and_key(repo, tmp_path, patch, key):
    data = yaml.safe_load((repo / "configs/smoke.yaml").read_text())
    for section, value in patch.items():
        data[section] = (
            {**data[section], **value}
            if isinstance(value, dict) and isinstance(data.get(section), dict)
            else value
        )
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(data))
    (tmp_path / "conditions").symlink_to(repo / "configs/conditions")
    with pytest.raises(ConfigFileError) as err:
        load_config(path)
    assert str(path) in str(err.value) and key in str(err.value)


def test_missing_condition_file_is_reported(repo, tmp_path):
    data = yaml.safe_load((repo / "configs/smoke.yaml").read_text())
    data["fleet"]["world"] = "nowhere.yaml"
    path = tmp_path / "cfg.yaml"
    path.write_text(yaml.safe_dump(data))
    (tmp_path / "conditions").symlink_to(repo / "configs/conditions")
    with pytest.raises(ConfigFileError, match="nowhere.yaml: file not found"):
        load_config(path)


def test_one_list_of_methods():
    from clusterte.config import EvaluationConfig
    from clusterte.methods import Row, method_names, methods_where

    # the defaults: the main rows (the baselines, the headline fleet method, the oracles), not
    # the variants or the attribution rows (they cost a fit each and say why, not whether, the
    # method wins)
    assert EvaluationConfig().methods == methods_where(lambda s: s.row is Row.MAIN and s.default)
    assert EvaluationConfig().methods == (
        "no_adapt",
        "rte",
        "aprol",
        "sim_mixture",
        "proposed_hybrid",
        "oracle",
        "oracle_rf",
    )
    assert len(set(method_names())) == len(method_names()) == 19


def test_variant_methods_need_their_clustering_options():
    from clusterte.config import ExperimentConfig

    off = {"subclusters": {"enabled": False}}
    with pytest.raises(ValueError, match="clustering.subclusters.enabled"):
        ExperimentConfig(name="x", evaluation={"methods": ["rte", "proposed_sub"]}, clustering=off)
    # the headline fleet method needs the sub-clusters: on by default (issue #30)
    ExperimentConfig(name="x", evaluation={"methods": ["rte", "proposed_hybrid"]})
    with pytest.raises(ValueError, match="clustering.finetune.enabled"):
        ExperimentConfig(name="x", evaluation={"methods": ["proposed_ft_sub"]})
    cfg = ExperimentConfig(
        name="x",
        evaluation={"methods": ["proposed_ft_sub"]},
        clustering={"subclusters": {"enabled": True}, "finetune": {"enabled": True}},
    )
    assert cfg.clustering.finetune.penalties
    # the calibrated mixtures read the calibration, which a config may leave unfitted
    no_cal = {"subclusters": {"calibration": False}}
    with pytest.raises(ValueError, match="proposed_cal: set clustering.subclusters.calibration"):
        ExperimentConfig(name="x", evaluation={"methods": ["proposed_cal"]}, clustering=no_cal)
    ExperimentConfig(name="x", evaluation={"methods": ["proposed_hybrid"]}, clustering=no_cal)
    # ... and so does a fleet that adapts with one (not only its later waves)
    with pytest.raises(ValueError, match="fleet.agent is proposed_cal: set clustering.subcl"):
        ExperimentConfig(
            name="x",
            evaluation={"methods": ["rte"]},
            fleet={"agent": "proposed_cal"},
            clustering=no_cal,
        )


def test_waves_adapt_with_any_fleet_method_that_has_its_options():
    from pydantic import ValidationError

    from clusterte.config import ExperimentConfig

    fleet = {"n_robots": 8, "waves": 2, "wave_agent": "proposed_sub"}
    off = {"subclusters": {"enabled": False}}
    with pytest.raises(ValueError, match="fleet.wave_agent is proposed_sub: set clustering.sub"):
        ExperimentConfig(name="x", fleet=fleet, clustering=off, evaluation={"methods": ["rte"]})
    cfg = ExperimentConfig(name="x", fleet=fleet)
    assert cfg.fleet.wave_agent == "proposed_sub"
    with pytest.raises(ValidationError, match="wave_agent"):
        ExperimentConfig(name="x", fleet={**fleet, "wave_agent": "rte"})
    # One wave never uses it: no options needed.
    assert ExperimentConfig(name="x", fleet={**fleet, "waves": 1}).fleet.waves == 1


def test_primary_comparisons_name_two_configured_methods():
    from clusterte.config import EvaluationConfig

    ev = EvaluationConfig(methods=["rte", "proposed"], primary=["proposed:rte"])
    assert ev.primary_pairs() == (("proposed", "rte"),)
    with pytest.raises(ValueError, match="'fleet_pooled' is not in evaluation.methods"):
        EvaluationConfig(methods=["rte", "proposed"], primary=["proposed:fleet_pooled"])
    with pytest.raises(ValueError, match="write two methods as 'a:b'"):
        EvaluationConfig(methods=["rte", "proposed"], primary=["proposed-rte"])


def test_a_comparison_is_written_a_colon_b_and_keyed_a_vs_b():
    from clusterte.comparisons import Comparison

    c = Comparison.parse("proposed_sub:rte")
    assert c == ("proposed_sub", "rte") and c.key == "proposed_sub_vs_rte"
    assert c.label == "proposed_sub − rte" and Comparison.from_key(c.key) == c
    for bad in ("rte", "rte:rte", ":rte", "a:b:c"):
        with pytest.raises(ValueError, match="write two methods as 'a:b'"):
            Comparison.parse(bad, "evaluation.primary")
    with pytest.raises(ValueError, match="not a comparison key"):
        Comparison.from_key("rte")


def test_the_planner_has_one_set_of_defaults():
    """``mcts:`` (MCTSSettings) takes its defaults from the library's MCTSConfig, and builds the
    planner's settings with its four values and the library's others."""
    import dataclasses

    from clusterte.adapt.mcts import MCTSConfig
    from clusterte.config import MCTSSettings

    library = MCTSConfig()
    assert MCTSSettings().planner() == library
    for name, value in MCTSSettings().model_dump().items():
        assert getattr(library, name) == value
    planner = MCTSSettings(iterations=200, max_depth=5).planner()
    assert planner == dataclasses.replace(library, iterations=200, max_depth=5)
