"""Controller, conditions, URDF and rollouts of the pybullet hexapod."""

from __future__ import annotations

import numpy as np
import pytest

from clusterte.sim.conditions import (
    ConditionSpec,
    ConfigFileError,
    load_condition,
    load_distribution,
)
from clusterte.sim.controller import HIP_SCALE, PITCH_SCALE, joint_table, sample_index, signals
from clusterte.sim.evaluator import evaluate_batch, shutdown_pools
from clusterte.sim.urdf import HexapodGeometry, hexapod_urdf
from clusterte.sim.world import HexapodWorld, SimSettings

FAST = SimSettings(timestep=1 / 100, solver_iterations=10, policy_duration=2.0, settle_duration=0.5)


def forward_gait() -> np.ndarray:
    """A tripod gait: hips sweep back while the other tripod lifts, so the robot walks forward."""
    p = np.zeros((6, 2, 3))
    for leg in range(6):
        group = 0.0 if leg in (0, 2, 4) else 0.5
        side = 0.0 if leg < 3 else 0.5
        p[leg, 0] = (1.0, (group + side) % 1.0, 0.5)
        p[leg, 1] = (1.0, (group + 0.75) % 1.0, 0.5)
    return p.ravel()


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
        ConditionSpec(missing_legs=(2,)),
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
    world.set_condition(ConditionSpec())
    first = world.rollout(forward_gait())
    second = world.rollout(forward_gait())
    assert second.start_pose == pytest.approx(first.end_pose)
    assert world.pose()[0] > first.end_pose[0] + 0.05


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
            fd, path = tempfile.mkstemp(suffix=".urdf")
            os.write(fd, hexapod_urdf(HexapodGeometry.for_condition(spec)).encode())
            os.close(fd)
            try:
                assert pb.loadURDF(path, physicsClientId=client) >= 0, spec
            finally:
                os.unlink(path)
    finally:
        pb.disconnect(client)
