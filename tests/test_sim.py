"""Controller, conditions, URDF and rollouts of the pybullet hexapod."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from conftest import forward_gait

from clusterte.sim.conditions import (
    ConditionSpec,
    ConfigFileError,
    load_condition,
    load_distribution,
)
from clusterte.sim.controller import HIP_SCALE, PITCH_SCALE, joint_table, sample_index, signals
from clusterte.sim.evaluator import evaluate_batch, shutdown_pools
from clusterte.sim.urdf import HexapodGeometry, hexapod_urdf
from clusterte.sim.world import ANCHOR_OPTIONS, HexapodWorld, SimSettings

FAST = SimSettings(timestep=1 / 100, solver_iterations=10, policy_duration=2.0, settle_duration=0.5)
FAST_PHYSICS = SimpleNamespace(
    timestep=1 / 100, solver_iterations=10, policy_duration=2.0, settle_duration=0.5
)
FAST_ANCHOR = SimSettings.anchor(
    timestep=1 / 100, solver_iterations=10, policy_duration=2.0, settle_duration=0.5
)


# --- controller ---------------------------------------------------------------------------


def test_controller_bounds_and_shape():
    rng = np.random.default_rng(0)
    for _ in range(20):
        t = joint_table(rng.random(36))
        assert t.shape == (18, 100)
        assert np.all(np.abs(t[0::3]) <= HIP_SCALE + 1e-12)
        assert np.all(np.abs(t[1::3]) <= PITCH_SCALE + 1e-12)
        np.testing.assert_array_equal(t[1::3], t[2::3])  # both pitch joints share one signal


def test_controller_duty_and_phase():
    base = signals(np.array([1.0]), np.array([0.0]), np.array([0.5]))[0]
    assert base[25] == pytest.approx(1.0) and base[75] == pytest.approx(-1.0)
    assert base.mean() == pytest.approx(0.0, abs=1e-12)
    shifted = signals(np.array([1.0]), np.array([0.3]), np.array([0.5]))[0]
    np.testing.assert_allclose(shifted, np.roll(base, -30))  # sample j = base[(j + 30) % 100]
    mostly_up = signals(np.array([1.0]), np.array([0.0]), np.array([0.8]))[0]
    assert mostly_up.mean() > 0.5
    np.testing.assert_array_equal(sample_index(np.array([0.0, 0.999, 1.0, 2.345])), [0, 99, 0, 34])


def test_centred21_smoothing_is_centred_and_uses_the_anchors_duty_rule():
    sq = signals(np.array([1.0]), np.array([0.0]), np.array([0.5]), "centred21")[0]
    # Up for samples 0..49, centred kernel: symmetric about 24.5 and about 74.5.
    np.testing.assert_allclose(sq[:50], sq[49::-1], atol=1e-12)
    np.testing.assert_allclose(sq[50:], -sq[:50], atol=1e-12)
    legacy = signals(np.array([1.0]), np.array([0.0]), np.array([0.5]))[0]
    assert abs(legacy[0] - legacy[49]) > 1e-3  # the legacy kernel is shifted half a sample
    # duty 0.555: "up" while j < 55.5 (56 samples) vs j < floor(55.5) (55 samples).
    square = signals(np.array([1.0]), np.array([0.0]), np.array([0.555]), "centred21")[0]
    same = signals(np.array([1.0]), np.array([0.0]), np.array([0.5599]), "centred21")[0]
    np.testing.assert_array_equal(square, same)  # both: j < 55.5 or 55.99, 56 samples up
    fewer = signals(np.array([1.0]), np.array([0.0]), np.array([0.5499]), "centred21")[0]
    assert square.sum() > fewer.sum()
    t = joint_table(np.random.default_rng(0).random(36), "centred21")
    assert np.all(np.abs(t[1::3]) <= PITCH_SCALE + 1e-12)
    with pytest.raises(ValueError, match="smoothing"):
        signals(np.array([1.0]), np.array([0.0]), np.array([0.5]), "box")


def test_controller_rejects_bad_params():
    with pytest.raises(ValueError, match="shape"):
        joint_table(np.zeros(35))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        joint_table(np.full(36, 1.5))


# --- conditions ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    "spec, message",
    [
        ({"missing_legs": [7]}, "leg id 7"),
        ({"friction": 0}, "friction"),
        ({"shortened_legs": {3: 1.5}}, "tibia scale"),
        ({"colour": "red"}, "colour"),
        ({"missing_legs": [1], "blocked_legs": [1]}, "both missing"),
        ({"motor_strength": 3.0}, "motor_strength"),
    ],
)
def test_bad_condition_files_name_file_and_key(tmp_path, spec, message):
    import yaml

    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(spec))
    with pytest.raises(ConfigFileError) as err:
        load_condition(path)
    assert str(path) in str(err.value) and message in str(err.value)


def test_distribution_sampling_is_seeded_and_prefix_stable(repo):
    dist = load_distribution(repo / "configs/conditions/evaluation.yaml")
    a, b = dist.sample(6, seed=3), dist.sample(8, seed=3)
    assert [s.model_dump() for _, s in a] == [s.model_dump() for _, s in b[:6]]
    assert [s.model_dump() for _, s in dist.sample(6, seed=4)] != [s.model_dump() for _, s in a]
    for _, spec in b:
        ConditionSpec.model_validate(spec.model_dump())  # jitter stays valid


def test_urdf_geometry_follows_condition():
    spec = ConditionSpec(
        missing_legs=(2,), shortened_legs={3: 0.5}, payload={"mass": 1.0, "offset": (0.05, 0.0)}
    )
    text = hexapod_urdf(HexapodGeometry.for_condition(spec))
    assert "leg2_hip" not in text and "leg3_hip" in text and 'name="payload"' in text
    assert '<origin xyz="0 0 -0.07"/>' in text  # tibia 0.14 m scaled by 0.5


def test_pexod_geometry_follows_the_published_shapes():
    text = hexapod_urdf(HexapodGeometry.for_condition(ConditionSpec(), "pexod"))
    assert '<origin xyz="0.0125 0 -0.1275"/><geometry><sphere' in text  # foot sphere centre
    assert '<box size="0.025 0.025 0.14"/>' in text and '<origin xyz="0.01 0.03 0"/>' in text
    short = hexapod_urdf(
        HexapodGeometry.for_condition(ConditionSpec(shortened_legs={3: 0.5}), "pexod")
    )
    assert '<origin xyz="0.0125 0 -0.06375"/>' in short  # the foot moves with the tibia
    legacy = hexapod_urdf(HexapodGeometry.for_condition(ConditionSpec()))
    assert "0.0125" not in legacy and '<origin xyz="0 0 -0.14"/>' in legacy
    with pytest.raises(ValueError, match="geometry"):
        HexapodGeometry.variant("hexapod")


def test_sim_settings_anchor_options_and_validation():
    assert SimSettings.anchor("friction") == SimSettings.legacy(link_friction=0.5)
    assert SimSettings() == SimSettings.anchor()  # the anchor's model is the default
    assert SimSettings.legacy().servo == "position" and SimSettings.legacy().link_friction == 1.0
    full = SimSettings.anchor()
    for group in ANCHOR_OPTIONS.values():
        for k, v in group.items():
            assert getattr(full, k) == v
    assert full.servo_gain == pytest.approx(31.83, abs=0.01)
    for bad in ({"servo": "torque"}, {"protocol": "later"}, {"link_friction": 0.0}):
        with pytest.raises(ValueError):
            SimSettings(**bad)
    with pytest.raises(ValueError, match="unknown anchor"):
        SimSettings.anchor("gravity")


def test_sim_config_mirrors_sim_settings():
    import dataclasses

    from clusterte.config import SimConfig
    from clusterte.sim.world import REALITY_FIELDS

    # The reality factors are a deployed robot's (the reality: section), not the design sim's.
    fields = {f.name for f in dataclasses.fields(SimSettings)} - {"check_every", *REALITY_FIELDS}
    assert set(SimConfig.model_fields) == fields
    assert SimConfig().settings() == SimSettings()
    assert SimConfig(**{k: getattr(SimSettings.anchor(), k) for k in fields}).settings() == (
        SimSettings.anchor()
    )


# --- rollouts -----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def world():
    w = HexapodWorld(settings=FAST)
    yield w
    w.close()


def outcome(world, spec, params=None):
    world.set_condition(spec)
    return world.rollout_from_reset(forward_gait() if params is None else params)


def test_forward_gait_walks_forward(world):
    r = outcome(world, ConditionSpec())
    assert r.valid and r.dx > 0.1 and abs(r.dy) < r.dx


@pytest.mark.parametrize(
    "spec",
    [
        # The middle leg of a tripod: without the front-left leg (2) the anchor's stiffer servo
        # keeps this gait at 93 % of its intact distance (legacy robot: under 80 %).
        ConditionSpec(missing_legs=(1,)),
        ConditionSpec(missing_legs=(0, 3)),
        ConditionSpec(friction=0.1),
        ConditionSpec(motor_strength=0.02),
        ConditionSpec(blocked_legs=(1, 4)),
    ],
    ids=["missing_one", "missing_two", "ice", "weak_motors", "blocked_two"],
)
def test_damage_and_low_friction_cut_forward_distance(world, spec):
    intact = outcome(world, ConditionSpec()).dx
    assert outcome(world, spec).dx < 0.8 * intact


def test_slope_shifts_forward_distance(world):
    up, flat, down = (outcome(world, ConditionSpec(slope_deg=s)).dx for s in (12.0, 0.0, -12.0))
    assert up < flat < down


def test_payload_and_passive_leg_change_outcome(world):
    intact = outcome(world, ConditionSpec()).outcome
    for spec in (
        ConditionSpec(payload={"mass": 2.0, "offset": (0.1, 0.08)}),
        ConditionSpec(passive_legs=(2,)),
        ConditionSpec(shortened_legs={2: 0.3}),
    ):
        assert np.linalg.norm(outcome(world, spec).outcome[:2] - intact[:2]) > 0.01


def test_reset_free_rollouts_continue_from_current_pose(world):
    """Settle, then act: the next action starts where the robot came to rest after the last."""
    world.set_condition(ConditionSpec())
    first = world.rollout(forward_gait())
    second = world.rollout(forward_gait())
    drift = np.hypot(*np.subtract(second.start_pose[:2], first.end_pose[:2]))
    assert drift < 0.1  # the settle's drift after a walk (docs/anchor.md §8: median 3 cm)
    assert world.pose()[0] > first.end_pose[0] + 0.05


def test_reset_free_legacy_protocol_starts_exactly_at_the_last_end():
    with HexapodWorld(settings=SimSettings.legacy(**vars(FAST_PHYSICS))) as w:
        w.set_condition(ConditionSpec())
        first = w.rollout(forward_gait())
        assert w.rollout(forward_gait()).start_pose == pytest.approx(first.end_pose)


def test_rollout_from_reset_is_bit_identical_after_other_rollouts(world):
    rng = np.random.default_rng(5)
    p = rng.random((3, 36))
    world.set_condition(ConditionSpec())
    a = world.rollout_from_reset(p[0]).outcome
    world.rollout(p[1])
    world.set_condition(ConditionSpec(friction=0.4))
    world.rollout_from_reset(p[2])
    world.set_condition(ConditionSpec())
    np.testing.assert_array_equal(world.rollout_from_reset(p[0]).outcome, a)


@pytest.fixture(scope="module")
def anchor_world():
    w = HexapodWorld(settings=FAST_ANCHOR)
    yield w
    w.close()


def test_anchor_model_walks_forward_and_holds_still_at_zero(anchor_world):
    r = outcome(anchor_world, ConditionSpec())
    assert r.valid and r.dx > 0.1 and abs(r.dy) < r.dx
    with HexapodWorld(settings=SimSettings.anchor(policy_duration=1.0)) as w:  # default physics
        still = w.rollout_from_reset(np.zeros(36))
    assert abs(still.dx) < 2e-3 and abs(still.dy) < 2e-3  # measured after the settle


def test_settle_then_act_measures_from_the_policys_start(anchor_world):
    anchor_world.set_condition(ConditionSpec())
    anchor_world.reset()
    r = anchor_world.rollout(forward_gait())
    assert r.start_pose != pytest.approx((0.0, 0.0, 0.0), abs=1e-9)  # the robot has landed
    assert np.hypot(*r.start_pose[:2]) < 0.01
    second = anchor_world.rollout(forward_gait())  # reset-free: settle, then act, again
    assert (
        np.hypot(second.start_pose[0] - r.end_pose[0], second.start_pose[1] - r.end_pose[1]) < 0.05
    )
    assert second.start_pose != r.end_pose


def test_anchor_options_run_every_damage_condition(anchor_world):
    intact = outcome(anchor_world, ConditionSpec()).dx
    for spec in (
        ConditionSpec(missing_legs=(2,)),
        ConditionSpec(blocked_legs=(1, 4)),
        ConditionSpec(passive_legs=(2,)),
        ConditionSpec(shortened_legs={2: 0.3}, payload={"mass": 1.0, "offset": (0.05, 0.0)}),
        ConditionSpec(slope_deg=10.0),
    ):
        r = outcome(anchor_world, spec)
        assert np.isfinite(r.dx) and r.dx != intact, spec


def test_batch_evaluator_identical_for_any_worker_count_and_order():
    params = np.random.default_rng(1).random((12, 36))
    spec = ConditionSpec(friction=0.6)
    one = evaluate_batch(params, spec, FAST, workers=1, chunk_size=5)
    two = evaluate_batch(params, spec, FAST, workers=2, chunk_size=3)
    rev = evaluate_batch(params[::-1], spec, FAST, workers=2, chunk_size=4)
    np.testing.assert_array_equal(one.outcomes, two.outcomes)
    np.testing.assert_array_equal(one.outcomes, rev.outcomes[::-1])
    shutdown_pools()


def test_batch_evaluator_rejects_bad_shape():
    with pytest.raises(ValueError, match=r"\(N, 36\)"):
        evaluate_batch(np.zeros((3, 10)), ConditionSpec(), FAST)


def test_dask_backend_matches_process_pool():
    distributed = pytest.importorskip("distributed")
    params = np.random.default_rng(2).random((6, 36))
    local = evaluate_batch(params, ConditionSpec(), FAST, workers=1)
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
    ) as cluster:
        remote = evaluate_batch(
            params, ConditionSpec(), FAST, dask_address=cluster.scheduler_address, chunk_size=2
        )
    np.testing.assert_array_equal(local.outcomes, remote.outcomes)


@pytest.mark.extended
def test_every_shipped_condition_builds_a_loadable_urdf(repo):
    """Regression: pybullet's URDF reader rejected some single-line files (jittered tibiae)."""
    import os
    import tempfile

    import pybullet as pb

    specs = []
    for name in ("evaluation", "world"):
        specs += [
            s
            for _, s in load_distribution(repo / f"configs/conditions/{name}.yaml").sample(
                60, seed=7
            )
        ]
    client = pb.connect(pb.DIRECT)
    try:
        for spec in specs:
            for variant in ("legacy", "pexod"):
                fd, path = tempfile.mkstemp(suffix=".urdf")
                os.write(fd, hexapod_urdf(HexapodGeometry.for_condition(spec, variant)).encode())
                os.close(fd)
                try:
                    assert pb.loadURDF(path, physicsClientId=client) >= 0, spec
                finally:
                    os.unlink(path)
    finally:
        pb.disconnect(client)


@pytest.mark.parametrize("settings", [FAST, SimSettings.legacy(**vars(FAST_PHYSICS))])
def test_passive_leg_is_unpowered_whatever_ran_before(settings):
    """Regression: a reused model kept the previous condition's motor on a now passive leg."""
    passive = ConditionSpec(passive_legs=(4,), friction=0.8)
    with HexapodWorld(passive, settings) as fresh:
        expected = fresh.rollout_from_reset(forward_gait()).outcome
    with HexapodWorld(ConditionSpec(), settings) as reused:
        reused.rollout_from_reset(forward_gait())
        reused.set_condition(passive)  # same body: the loaded model is reused
        np.testing.assert_array_equal(reused.rollout_from_reset(forward_gait()).outcome, expected)


def test_a_reused_world_gives_what_a_fresh_one_gives_for_every_condition(repo):
    """What a pool worker does: one world, condition after condition. Nothing may leak."""
    from clusterte.sim.conditions import load_condition_list, load_distribution

    conditions = repo / "configs/conditions"
    specs = [
        c.spec
        for f in ("evaluation.yaml", "world.yaml")
        for c in load_distribution(conditions / f).conditions
    ]
    specs += load_condition_list(conditions / "novel.yaml")
    params = np.random.default_rng(3).random((2, 36))
    with HexapodWorld(ConditionSpec(), FAST) as reused:
        for spec in specs:
            reused.set_condition(spec)
            got = [reused.rollout_from_reset(p).outcome for p in params]
            with HexapodWorld(spec, FAST) as fresh:
                want = [fresh.rollout_from_reset(p).outcome for p in params]
            np.testing.assert_array_equal(got, want, err_msg=spec.name)
