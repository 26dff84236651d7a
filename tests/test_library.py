"""The simulated library sampled from the deployment families (issue #30)."""

from __future__ import annotations

import numpy as np
import pytest


def test_the_library_covers_every_family_on_every_leg():
    from clusterte.sim.families import library_distribution

    lib = library_distribution(0)
    specs = [c.spec for c in lib.conditions]
    assert len({s.name for s in specs}) == len(specs) == 18 + 1 + 2 + 8
    for leg in range(6):
        assert any(s.missing_legs == (leg,) and s.friction == 1.0 for s in specs)
        assert any(s.blocked_legs == (leg,) and s.payload.mass == 0.0 for s in specs)
        assert any(set(s.shortened_legs) == {leg} and s.friction == 1.0 for s in specs)
    compounds = [s for s in specs if s.name.count("_") >= 3 or "weak_motors_" in s.name]
    assert len(compounds) == 8
    damaged = [
        bool(s.missing_legs or s.blocked_legs or s.shortened_legs or s.motor_strength < 1.0)
        for s in compounds
    ]
    on_ice = [s.friction < 1.0 for s in compounds]
    loaded = [s.payload.mass > 0.0 for s in compounds]
    assert all(damaged) and sum(on_ice) == 4 and sum(loaded) == 4
    # magnitudes from the families' ranges, the same draws as a fleet world's
    for s in specs:
        assert all(0.4 <= v <= 0.7 for v in s.shortened_legs.values())
        assert s.motor_strength == 1.0 or 0.1 <= s.motor_strength <= 0.4
        assert s.friction == 1.0 or 0.15 <= s.friction <= 0.4
        assert s.payload.mass == 0.0 or 0.8 <= s.payload.mass <= 2.0


def test_the_library_is_a_function_of_its_seed():
    from clusterte.sim.families import library_distribution

    a, b, c = library_distribution(0), library_distribution(0), library_distribution(1)
    assert a == b
    assert [x.spec.name for x in a.conditions][:21] == [x.spec.name for x in c.conditions][:21]
    assert a != c  # other magnitudes (and compound legs)


def test_a_smaller_library_and_bad_families_are_refused_with_what_to_do():
    from clusterte.sim.families import library_entries

    rng = np.random.default_rng(0)
    small = library_entries(rng, damages=("missing",), environments=("ice",), legs=(0, 3))
    assert [e.spec.name for e in small] == [
        "lib_missing_0",
        "lib_missing_3",
        "lib_ice",
        "lib_missing_0_ice",
    ] or [e.spec.name for e in small][:3] == ["lib_missing_0", "lib_missing_3", "lib_ice"]
    with pytest.raises(ValueError, match="unknown families"):
        library_entries(rng, damages=("melted",))
    with pytest.raises(ValueError, match="name legs in"):
        library_entries(rng, legs=(6,))


def test_the_config_samples_each_entry_once_and_says_when_it_cannot(repo):
    from clusterte.condition_outcomes import sample_conditions
    from clusterte.config import ConditionsConfig, ExperimentConfig

    lib = {"damages": ["missing", "blocked"], "environments": ["ice"], "compounds": False}
    cfg = ExperimentConfig(
        name="x", conditions={"distribution": None, "library": lib, "n_conditions": 13}
    )
    dist = cfg.evaluation_distribution()
    assert len(dist.conditions) == 13
    conds = sample_conditions(dist, 13, 2, cfg.seed)
    train = conds[conds["split"] == "train"]
    assert sorted(train["source"]) == sorted(dist.names)  # every entry once, jittered
    with pytest.raises(ValueError, match="n_conditions 12 < the library's 13 entries"):
        ConditionsConfig(distribution=None, library=lib, n_conditions=12)
    with pytest.raises(ValueError, match="name a distribution file, a library, or both"):
        ConditionsConfig(distribution=None)
    evaluation = str(repo / "configs/conditions/evaluation.yaml")
    both = ExperimentConfig(
        name="x", conditions={"distribution": evaluation, "library": lib, "n_conditions": 28}
    )
    names = both.evaluation_distribution().names
    assert names[:13] == dist.names and len(names) == 13 + 15  # then evaluation.yaml's
    with pytest.raises(ValueError, match="n_conditions 20 < the 28 entries of the library and"):
        ExperimentConfig(
            name="x", conditions={"distribution": evaluation, "library": lib, "n_conditions": 20}
        )


def test_a_config_without_a_library_keeps_its_hash():
    """``conditions.library`` at None is hashed as absent (KEYED_WHEN_SET)."""
    from clusterte.config import ExperimentConfig

    plain = ExperimentConfig(name="x", conditions={"distribution": "none.yaml"})
    with_lib = ExperimentConfig(
        name="x", conditions={"distribution": "none.yaml", "library": {}, "n_conditions": 44}
    )
    assert plain.conditions.library is None
    assert plain.section_hash("conditions") != with_lib.section_hash("conditions")
    data = plain.model_dump(mode="json")
    data["conditions"].pop("library")
    assert ExperimentConfig.model_validate(data).section_hash("conditions") == plain.section_hash(
        "conditions"
    )
