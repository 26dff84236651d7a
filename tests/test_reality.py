"""The reality model: SimSettings' reality factors in pybullet, RealityModel, its config."""

from __future__ import annotations

import dataclasses

import numpy as np
import pybullet as pb
import pytest
import yaml
from conftest import forward_gait

from clusterte.config import ExperimentConfig, RealityConfig, load_config
from clusterte.seeding import reality_rng
from clusterte.sim.conditions import ConditionSpec, ConfigFileError
from clusterte.sim.controller import N_SAMPLES, joint_table
from clusterte.sim.reality import FACTORS, RealityModel
from clusterte.sim.world import JOINT_DAMPING_LIMIT, HexapodWorld, SimSettings

SHORT = SimSettings(timestep=0.01, solver_iterations=10, policy_duration=1.0, settle_duration=0.3)
ALL_DEFAULTS = dict(
    mass_scale=1.0,
    joint_damping=0.0,
    actuation_delay=0,
    restitution=0.0,
    contact_stiffness=None,
    contact_damping=None,
)


def short(**kw) -> SimSettings:
    return dataclasses.replace(SHORT, **kw)


def outcomes(settings: SimSettings, spec: ConditionSpec | None = None) -> np.ndarray:
    """From reset: the forward gait and two random policies; then two reset-free rollouts."""
    params = [forward_gait(), *np.random.default_rng(7).random((2, 36))]
    with HexapodWorld(spec, settings) as w:
        out = [w.rollout_from_reset(p).outcome for p in params]
        w.reset()
        out += [w.rollout(p).outcome for p in params[:2]]
    return np.array(out)


def base_trace(settings: SimSettings, params: np.ndarray) -> np.ndarray:
    """Base height after every physics step of one rollout from a reset, shape (steps,)."""
    with HexapodWorld(settings=settings) as w:
        w.reset()
        z: list[float] = []
        w.rollout(
            params,
            on_step=lambda k: z.append(
                pb.getBasePositionAndOrientation(w._robot, physicsClientId=w.client)[0][2]
            ),
        )
    return np.array(z)


# --- SimSettings: defaults ------------------------------------------------------------------


def test_default_reality_fields_are_bit_identical_and_make_no_call(monkeypatch):
    explicit = short(**ALL_DEFAULTS)
    assert explicit == SHORT
    ref = outcomes(SHORT)
    calls: list[tuple[str, dict]] = []
    for name in ("changeDynamics", "getDynamicsInfo", "getJointStates"):
        real = getattr(pb, name)
        monkeypatch.setattr(
            pb, name, lambda *a, _n=name, _f=real, **kw: calls.append((_n, kw)) or _f(*a, **kw)
        )
    np.testing.assert_array_equal(outcomes(explicit), ref)
    assert {n for n, _ in calls} == {"changeDynamics"}
    extra = {"mass", "localInertiaDiagonal", "jointDamping", "restitution", "contactStiffness"}
    assert not [kw for _, kw in calls if extra & set(kw)]


# --- SimSettings: each factor ----------------------------------------------------------------


def test_mass_scale_scales_the_robots_links_not_the_payload():
    spec = ConditionSpec(payload={"mass": 0.5, "offset": (0.0, 0.0)})
    masses = {}
    for scale in (1.0, 1.5):
        with HexapodWorld(spec, short(mass_scale=scale)) as w:
            n = pb.getNumJoints(w._robot, physicsClientId=w.client)
            masses[scale] = [
                pb.getDynamicsInfo(w._robot, link, physicsClientId=w.client)[:3:2]
                for link in range(-1, n)
            ]
    payload = len(masses[1.0]) - 1  # the last link
    for link, ((m0, i0), (m1, i1)) in enumerate(zip(masses[1.0], masses[1.5], strict=True)):
        factor = 1.0 if link == payload else 1.5
        assert m1 == pytest.approx(factor * m0)
        np.testing.assert_allclose(i1, np.multiply(i0, factor), rtol=1e-5)


def test_heavier_robot_walks_shorter_when_its_motors_are_torque_limited():
    # Full 30 N m servos never saturate: a uniform mass scale is then a similarity of the
    # dynamics (gravity, contacts and friction all scale with mass). With weak motors it is not.
    full = [outcomes(short(mass_scale=m))[0] for m in (1.0, 1.5)]
    np.testing.assert_allclose(full[0], full[1], atol=1e-6)
    weak = ConditionSpec(motor_strength=0.07)
    dx = [outcomes(short(mass_scale=m), weak)[0, 0] for m in (1.0, 1.5, 2.0)]
    assert dx[0] > 0.1 and dx[0] > dx[1] + 0.01 > dx[2] + 0.02


def test_joint_damping_slows_unpowered_joints_and_changes_the_walk():
    # An unpowered robot collapses from its drop: with damped joints it folds slower (higher
    # at the same instant) and its joints' peak speed drops.
    limp = ConditionSpec(passive_legs=(0, 1, 2, 3, 4, 5))
    height, peak = [], []
    for d in (0.0, 0.01, 0.025):
        with HexapodWorld(limp, short(joint_damping=d)) as w:
            z: list[float] = []
            v: list[float] = []

            def record(k, w=w, z=z, v=v):
                z.append(pb.getBasePositionAndOrientation(w._robot, physicsClientId=w.client)[0][2])
                states = pb.getJointStates(w._robot, w._joints, physicsClientId=w.client)
                v.append(max(abs(st[1]) for st in states))

            w.reset()
            w.rollout(np.zeros(36), on_step=record)
        height.append(z[13])
        peak.append(max(v))
    assert height[0] < height[1] < height[2] and height[2] - height[0] > 0.01
    assert peak[0] > peak[1] > peak[2] and peak[2] < 0.8 * peak[0]
    # Passive legs of a walking robot: finite (pybullet's explicit damping would blow them up).
    walk = outcomes(short(joint_damping=0.025), ConditionSpec(passive_legs=(1, 4)))
    assert np.all(np.isfinite(walk)) and np.abs(walk[:, :2]).max() < 0.5
    assert not np.array_equal(outcomes(short(joint_damping=0.025)), outcomes(SHORT))


def test_joint_damping_follows_which_joints_are_powered_on_a_reused_world(monkeypatch):
    # pybullet cannot report a joint's damping (getJointInfo keeps the URDF's): record the calls.
    calls: dict[int, float] = {}
    real = pb.changeDynamics

    def record(body, link, **kw):
        if "jointDamping" in kw:
            calls[link] = kw["jointDamping"]
        return real(body, link, **kw)

    monkeypatch.setattr(pb, "changeDynamics", record)
    with HexapodWorld(settings=short(joint_damping=0.02)) as w:
        for spec in (ConditionSpec(passive_legs=(2,)), ConditionSpec(), ConditionSpec()):
            calls.clear()
            w.set_condition(spec)  # the same body each time: the loaded model is reused
            assert calls == {
                j: 0.0 if row // 3 in spec.passive_legs else 0.02
                for j, row in zip(w._joints, w._rows, strict=True)
            }


def _target_trace(world: HexapodWorld, params: np.ndarray, reset: bool = True) -> np.ndarray:
    """The motor targets in force at every physics step of one rollout, shape (steps, 18)."""
    sent: dict[str, np.ndarray] = {}
    real = world._send_targets

    def record(joints, target, *rest):
        sent["target"] = np.array(target, dtype=float)
        real(joints, target, *rest)

    world._send_targets = record
    trace: list[np.ndarray] = []
    if reset:
        world.reset()
    world.rollout(params, on_step=lambda k: trace.append(sent["target"].copy()))
    del world._send_targets
    return np.array(trace)


@pytest.mark.parametrize("delay", [1, 3])
def test_actuation_delay_shifts_the_commanded_trajectory_by_k_updates(delay):
    p = np.random.default_rng(0).random(36)
    table = joint_table(p, SHORT.smoothing)  # (18, 100), every leg powered
    n_settle = round(SHORT.settle_duration / SHORT.timestep)
    n_policy = round(SHORT.policy_duration / SHORT.timestep)
    ticks = np.array([int(k * SHORT.timestep * N_SAMPLES) for k in range(n_policy)])

    def expected(d: int) -> np.ndarray:
        cols = ticks - d
        out = table[:, cols % N_SAMPLES].T.copy()
        out[cols < 0] = 0.0  # still the settle's neutral hold
        return out

    with HexapodWorld(settings=SHORT) as w:
        now = _target_trace(w, p)
    with HexapodWorld(settings=short(actuation_delay=delay)) as w:
        late = _target_trace(w, p)
        again = _target_trace(w, p, reset=False)  # reset-free: the FIFO carries over
    np.testing.assert_array_equal(now[:n_settle], 0.0)
    np.testing.assert_array_equal(now[n_settle:], expected(0))
    np.testing.assert_array_equal(late[:n_settle], 0.0)
    np.testing.assert_array_equal(late[n_settle:], expected(delay))
    # The next action's hold starts with the last `delay` targets of this one.
    np.testing.assert_array_equal(again[:delay], expected(0)[-delay:])
    np.testing.assert_array_equal(again[delay:n_settle], 0.0)
    assert short(actuation_delay=delay).actuation_delay_seconds == pytest.approx(delay / 100)


def test_actuation_delay_changes_the_walk():
    ref = outcomes(SHORT)[0]
    late = [outcomes(short(actuation_delay=d))[0] for d in (2, 5)]
    assert all(np.linalg.norm(o[:2] - ref[:2]) > 0.005 for o in late)
    assert late[1][0] < ref[0]  # 50 ms late: the tripod's steps overlap worse


def test_restitution_makes_the_drop_bounce():
    rebound = []
    for r in (0.0, 0.5, 0.9):
        z = base_trace(short(restitution=r), np.zeros(36))
        low = int(np.argmin(z[:20]))
        rebound.append(z[low : low + 15].max() - z[low])
    assert rebound[0] < rebound[1] < rebound[2] and rebound[2] > 3 * rebound[0]


def test_soft_contacts_let_the_robot_sink():
    rest = [
        base_trace(short(**kw), np.zeros(36))[-1]
        for kw in ({}, dict(contact_stiffness=1e4, contact_damping=100.0),
                   dict(contact_stiffness=3e3, contact_damping=100.0))
    ]  # fmt: skip
    assert rest[0] > rest[1] > rest[2] and rest[0] - rest[2] > 5e-4
    assert not np.array_equal(
        outcomes(short(contact_stiffness=3e3, contact_damping=100.0))[0], outcomes(SHORT)[0]
    )


def test_a_reused_world_gives_what_a_fresh_one_gives_under_a_reality():
    s = short(mass_scale=1.2, joint_damping=0.02, actuation_delay=2, restitution=0.3,
              contact_stiffness=2e4, contact_damping=150.0)  # fmt: skip
    specs = [ConditionSpec(passive_legs=(2,)), ConditionSpec(), ConditionSpec(friction=0.4)]
    p = forward_gait()
    with HexapodWorld(settings=s) as reused:
        got = []
        for spec in specs:
            reused.set_condition(spec)
            got.append(reused.rollout_from_reset(p).outcome)
    for spec, o in zip(specs, got, strict=True):
        with HexapodWorld(spec, s) as fresh:
            np.testing.assert_array_equal(fresh.rollout_from_reset(p).outcome, o)


@pytest.mark.parametrize(
    "kw, message",
    [
        ({"mass_scale": 0.0}, "mass_scale"),
        ({"joint_damping": -0.1}, "joint_damping"),
        ({"joint_damping": 0.05}, "unstable"),  # 0.05 * 0.01 > JOINT_DAMPING_LIMIT
        ({"actuation_delay": 1.5}, "actuation_delay"),
        ({"actuation_delay": -1}, "actuation_delay"),
        ({"restitution": 1.5}, "restitution"),
        ({"contact_stiffness": 1e4}, "together"),
        ({"contact_damping": 10.0}, "together"),
        ({"contact_stiffness": -1.0, "contact_damping": 10.0}, "contact_stiffness"),
        ({"contact_stiffness": 1e4, "contact_damping": -1.0}, "contact_damping"),
        ({"solver_iterations": 0}, "solver_iterations"),
    ],
)
def test_sim_settings_reject_bad_reality_fields(kw, message):
    with pytest.raises(ValueError, match=message):
        short(**kw)


def test_joint_damping_bound_scales_with_timestep_and_mass():
    assert short(joint_damping=JOINT_DAMPING_LIMIT / 0.01).joint_damping > 0
    fine = dataclasses.replace(SHORT, timestep=1 / 480, joint_damping=0.1)
    assert fine.joint_damping == 0.1
    with pytest.raises(ValueError, match="unstable"):
        short(joint_damping=JOINT_DAMPING_LIMIT / 0.01, mass_scale=0.9)
    assert short(actuation_delay=np.int64(2)).actuation_delay == 2


# --- RealityModel ---------------------------------------------------------------------------


def test_identity_model_returns_the_design_and_draws_nothing():
    rng = np.random.default_rng(0)
    state = rng.bit_generator.state
    for m in (RealityModel.none(), RealityModel(jitter={"mass_scale": 0.0})):
        assert m.is_identity and m.factors() == ()
        assert m.robot_settings(SHORT, rng) is SHORT
        y = np.array([0.1, -0.2, 3.0])
        out = m.measure(y, rng)
        np.testing.assert_array_equal(out, y)
        assert out is not y
    assert rng.bit_generator.state == state
    assert RealityConfig().model() == RealityModel.none()
    assert ExperimentConfig(name="x").reality.model().is_identity


def test_systematic_values_are_applied():
    m = RealityModel(
        systematic={
            "timestep": 1 / 480,
            "solver_iterations": 100,
            "mass_scale": 1.15,
            "joint_damping": 0.05,
            "servo_gain_scale": 0.8,
            "actuation_delay": 2,
            "link_friction_scale": 0.8,
            "restitution": 0.2,
            "contact_stiffness": 3e4,
            "contact_damping": 200.0,
        }
    )
    assert m.factors() == FACTORS and not m.is_identity
    rng = np.random.default_rng(0)
    state = rng.bit_generator.state
    s = m.robot_settings(SHORT, rng)
    assert rng.bit_generator.state == state  # no jitter: nothing drawn
    assert s.timestep == 1 / 480 and s.solver_iterations == 100
    assert isinstance(s.solver_iterations, int) and isinstance(s.actuation_delay, int)
    assert s.mass_scale == 1.15 and s.joint_damping == 0.05 and s.actuation_delay == 2
    assert s.servo_gain == pytest.approx(0.8 * SHORT.servo_gain)
    assert s.link_friction == pytest.approx(0.8 * SHORT.link_friction)
    assert (s.restitution, s.contact_stiffness, s.contact_damping) == (0.2, 3e4, 200.0)
    assert (s.policy_duration, s.servo, s.geometry) == (
        SHORT.policy_duration,
        SHORT.servo,
        SHORT.geometry,
    )


def test_jitter_is_seeded_clipped_rounded_and_exact_at_sd_zero():
    m = RealityModel(
        systematic={"mass_scale": 1.1, "actuation_delay": 2, "restitution": 0.05},
        jitter={"mass_scale": 0.05, "actuation_delay": 1.0, "restitution": 0.5, "timestep": 0.0},
    )
    robots = [m.robot_settings(SHORT, reality_rng(0, k)) for k in range(200)]
    assert robots[:5] == [m.robot_settings(SHORT, reality_rng(0, k)) for k in range(5)]
    assert robots[0] != robots[1]
    mass = np.array([r.mass_scale for r in robots])
    assert mass.mean() == pytest.approx(1.1, abs=0.015) and mass.std() == pytest.approx(0.05, 0.2)
    delays = {r.actuation_delay for r in robots}
    assert all(isinstance(d, int) and d >= 0 for d in delays) and len(delays) >= 4
    rest = np.array([r.restitution for r in robots])
    assert rest.min() == 0.0 and rest.max() <= 1.0 and (rest == 0.0).mean() > 0.3  # clipped
    assert {r.timestep for r in robots} == {SHORT.timestep}  # sd 0 -> exact
    # Jitter alone centres on the design's value (1 for a scale); the draw of a factor does not
    # depend on which other factors are jittered.
    alone = RealityModel(jitter={"servo_gain_scale": 0.1})
    both = RealityModel(jitter={"servo_gain_scale": 0.1, "mass_scale": 0.05})
    a, b = (x.robot_settings(SHORT, reality_rng(3, 1)) for x in (alone, both))
    assert a.servo_gain == b.servo_gain != SHORT.servo_gain and a.mass_scale == 1.0
    gains = [alone.robot_settings(SHORT, reality_rng(3, k)).servo_gain for k in range(200)]
    assert np.mean(gains) / SHORT.servo_gain == pytest.approx(1.0, abs=0.03)


def test_jittered_joint_damping_stays_below_the_stability_bound():
    m = RealityModel(systematic={"joint_damping": 0.02}, jitter={"joint_damping": 0.05})
    d = [m.robot_settings(SHORT, reality_rng(1, k)).joint_damping for k in range(100)]
    assert min(d) == 0.0 and max(d) == pytest.approx(JOINT_DAMPING_LIMIT / SHORT.timestep)


def test_a_damping_clipped_to_the_bound_passes_the_simulators_check():
    """Regression (a robustness draw, issue #23): LIMIT * mass / timestep can round one ulp
    above the bound SimSettings checks, which then refused the robot."""
    design = dataclasses.replace(SHORT, timestep=1 / 120)
    masses = np.linspace(0.8, 1.6, 801)
    limit = JOINT_DAMPING_LIMIT
    naive = [m for m in masses if (limit * m / design.timestep) * design.timestep > limit * m]
    assert naive  # the rounding this guards against occurs at this timestep
    for mass in naive[:50]:
        model = RealityModel(
            systematic={"mass_scale": float(mass), "joint_damping": 0.03},
            jitter={"joint_damping": 1.0},
        )
        for k in range(4):
            settings = model.robot_settings(design, reality_rng(2, k))  # validates
            assert settings.joint_damping * settings.timestep <= limit * settings.mass_scale


def test_odometry_noise_statistics():
    sd = (0.01, 0.02, 0.05)
    m = RealityModel(odometry_noise=sd)
    assert not m.is_identity and m.factors() == ()
    assert m.robot_settings(SHORT, np.random.default_rng(0)) is SHORT
    truth = np.tile([0.2, -0.1, 0.3], (20000, 1))
    err = m.measure(truth, np.random.default_rng(1)) - truth
    np.testing.assert_allclose(err.mean(0), 0.0, atol=1e-3)
    np.testing.assert_allclose(err.std(0), sd, rtol=0.03)
    one = m.measure(np.array([0.0, 0.0, np.pi - 1e-9]), np.random.default_rng(2))
    assert one.shape == (3,) and -np.pi <= one[2] < np.pi  # dyaw wrapped
    assert np.isnan(m.measure(np.array([np.nan, 0.0, 0.0]), np.random.default_rng(0))[0])
    with pytest.raises(ValueError, match="shape"):
        m.measure(np.zeros(4), np.random.default_rng(0))


@pytest.mark.parametrize(
    "kw, message",
    [
        ({"systematic": {"gravity": 9.0}}, "allowed: timestep, solver_iterations"),
        ({"jitter": {"friction": 0.1}}, "unknown factor"),
        ({"systematic": {"mass_scale": 0.0}}, "mass_scale"),
        ({"systematic": {"restitution": 2.0}}, "restitution"),
        ({"systematic": {"actuation_delay": 1.5}}, "integer"),
        ({"systematic": {"contact_stiffness": 1e4}}, "together"),
        ({"jitter": {"contact_damping": 5.0}}, "needs a systematic"),
        ({"jitter": {"mass_scale": -0.1}}, "sd"),
        ({"odometry_noise": (0.01, -0.01, 0.0)}, "odometry_noise"),
        ({"odometry_noise": (0.01, 0.01)}, "odometry_noise"),
    ],
)
def test_reality_model_validation(kw, message):
    with pytest.raises(ValueError, match=message):
        RealityModel(**kw)


def test_reality_model_is_frozen_hashable_and_picklable():
    import pickle

    m = RealityModel({"mass_scale": 1.1}, {"mass_scale": 0.02}, (0.01, 0.01, 0.02))
    assert pickle.loads(pickle.dumps(m)) == m and hash(m) == hash(pickle.loads(pickle.dumps(m)))
    with pytest.raises(TypeError):
        m.systematic["mass_scale"] = 2.0  # type: ignore[index]
    assert m.as_dict() == {
        "systematic": {"mass_scale": 1.1},
        "jitter": {"mass_scale": 0.02},
        "odometry_noise": [0.01, 0.01, 0.02],
    }


# --- config and seeding ---------------------------------------------------------------------


def test_reality_config_section(repo, tmp_path):
    cfg = RealityConfig(systematic={"servo_gain_scale": 0.8}, odometry_noise=(0.01, 0.01, 0.02))
    assert cfg.model() == RealityModel({"servo_gain_scale": 0.8}, {}, (0.01, 0.01, 0.02))
    data = yaml.safe_load((repo / "configs/smoke.yaml").read_text())
    (tmp_path / "conditions").symlink_to(repo / "configs/conditions")
    data["reality"] = {"systematic": {"mass_scale": 1.1, "actuation_delay": 2}}
    path = tmp_path / "ok.yaml"
    path.write_text(yaml.safe_dump(data))
    assert load_config(path).reality.model().systematic == {"mass_scale": 1.1, "actuation_delay": 2}
    data["reality"] = {"systematic": {"mass": 1.1}}
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigFileError, match="reality") as err:
        load_config(path)
    assert "allowed" in str(err.value)


def test_reality_rng_is_one_stream_per_robot():
    a = reality_rng(0, 5).random(3)
    np.testing.assert_array_equal(a, reality_rng(0, 5).random(3))
    assert not np.array_equal(a, reality_rng(0, 6).random(3))
    assert not np.array_equal(a, reality_rng(1, 5).random(3))


# --- the gap benchmark's proposed reality ----------------------------------------------------


def test_the_benchmarks_proposed_reality_is_a_valid_config_section(repo, monkeypatch):
    monkeypatch.syspath_prepend(str(repo / "benchmarks"))
    import reality_gap

    m = reality_gap.PROPOSED
    assert m.factors() == FACTORS and m.odometry_noise == (0.01, 0.01, 0.02)
    assert m.systematic["timestep"] == 1 / 480 and m.systematic["actuation_delay"] == 2
    design = load_config(repo / "configs/quick.yaml").sim.settings()
    robots = [m.robot_settings(design, reality_rng(0, k)) for k in range(50)]
    assert all(r.timestep == 1 / 480 and r.solver_iterations == 100 for r in robots)
    rows = reality_gap.single_factor_rows(m)
    assert len(rows) == len(FACTORS) - 2  # physics and contact are one row each
    for row in rows.values():  # every factor alone is valid at the design's physics
        row.robot_settings(design, np.random.default_rng(0))
    # gap(): rows of (dx, dy, dyaw, end pose, flipped, body contact, nonfinite)
    a = np.zeros((3, 9))
    a[:, 0] = 1.0
    b = a.copy()
    b[:, 1] = [0.1, 0.2, 5.0]
    b[2, 6] = 1.0  # flipped: left out of the error
    g = reality_gap.gap(a, b)
    assert g["n_valid"] == 2 and g["xy_error_mean"] == pytest.approx(0.15)
    assert g["flip_rate"] == pytest.approx(1 / 3) and g["walk_design_mean"] == 1.0


# ---------------------------------------------------------------------------------------------
# Deployed robots: the fleet's and the test cases' physics and odometry
# ---------------------------------------------------------------------------------------------


def test_robot_reality_is_the_design_without_a_model_and_keyed_by_the_robot():
    from clusterte.fleet import robot_reality

    design = SimSettings()
    assert robot_reality(None, design, 0, 7)[0] is design
    model = RealityModel({"mass_scale": 1.15}, {"mass_scale": 0.05})
    a, _ = robot_reality(model, design, 0, 7)
    b, _ = robot_reality(model, design, 0, 7)
    c, _ = robot_reality(model, design, 0, 8)
    assert a == b != c and a.mass_scale != 1.0
    # The odometry generator continues after the physics draws of reality_rng.
    rng = reality_rng(0, 7)
    model.robot_settings(design, rng)
    assert robot_reality(model, design, 0, 7)[1].random() == rng.random()


def test_the_agent_and_the_log_see_the_odometry_not_the_physics(fake_world):

    from clusterte.adapt.agents import Component, MixtureAgent, kernels_from
    from clusterte.adapt.episode import ArenaTask, run_episode
    from clusterte.adapt.mcts import Arena, MCTSConfig

    K = 8
    X = np.linspace(-0.5, 0.5, 2 * K).reshape(K, 2)
    agent = MixtureAgent(
        "rte", [Component(np.zeros((K, 3)), kernels_from("se", 0.3, 2, 0.01, 1e-4))], X
    )
    seen = []
    agent.observe = lambda a, y: seen.append(np.array(y))  # record what the agent is told
    task = ArenaTask(Arena(-2, 2, -2, 2), np.array([[1.5, 0.0]]), 3)
    steps = run_episode(
        fake_world(lambda params: (0.1, False)),
        np.zeros((K, 36)),
        agent,
        task,
        MCTSConfig(iterations=5, max_depth=1),
        np.random.default_rng(0),
        measure=lambda y: y + np.array([0.5, 0.0, 0.0]),
    )
    assert np.allclose([y[0] for y in seen], 0.6) and np.allclose(steps["dx"], 0.6)
    assert np.allclose(np.diff(steps["end_x"]), 0.1)  # the poses are the physics'


def test_every_job_of_a_case_is_the_same_deployed_robot():
    from types import SimpleNamespace

    from clusterte.cases import CaseSetup, case_jobs
    from clusterte.fleet import TaskSettings

    model = RealityModel({"servo_gain_scale": 0.8}, {}, (0.01, 0.01, 0.02))
    case = SimpleNamespace(case="seen-000", test_set="seen", condition="intact", spec="{}", seed=11)
    task = TaskSettings((-1, 1, -1, 1), (), 0.25, 1, 2, 0.3)
    setup = CaseSetup(["rte"], "c.npz", SimSettings(), task, {}, planner_seeds=2, reality=model,
                      reality_seed=3)  # fmt: skip
    jobs = case_jobs(case, setup, {})
    assert {(j.reality, j.reality_seed, j.seed) for j in jobs} == {(model, 3, 11)}


def test_every_job_of_a_case_is_scored_on_the_same_probe_policies(tmp_path):
    """The probe set follows the case (its seed and its test robot's oracle table): every
    method and planner replicate gets the same policies; the intact reference gets none."""
    from types import SimpleNamespace

    from clusterte.adapt.context import OraclePrior
    from clusterte.cases import CaseSetup, case_jobs
    from clusterte.fleet import TaskSettings, robot_probe

    K = 50
    outcomes = np.random.default_rng(0).normal(size=(K, 3))
    outcomes[7] = np.nan
    table = str(OraclePrior(outcomes, np.ones(3)).save(tmp_path / "oracle.npz"))
    ctx = SimpleNamespace(K=K, filled=lambda o: np.where(np.isfinite(o), o, 0.0))
    case = SimpleNamespace(case="seen-000", test_set="seen", condition="c", spec="{}", seed=11)
    task = TaskSettings((-1, 1, -1, 1), (), 0.25, 1, 2, 0.3)
    setup = CaseSetup(
        ["rte", "sim_mixture"], "c.npz", SimSettings(), task, {}, planner_seeds=2, probe_policies=K
    )
    jobs = case_jobs(case, setup, {}, probe_path=table)
    tested = [j for j in jobs if j.method != "no_adapt"]
    assert len(tested) == 4 and jobs[-1].probe_path is None and jobs[-1].probe_policies == 0
    probes = [robot_probe(j, ctx) for j in tested]
    for p in probes[1:]:
        np.testing.assert_array_equal(p.policy_ids, probes[0].policy_ids)
    # all K drawn: every policy once, the non-finite one as a zero move
    np.testing.assert_array_equal(probes[0].policy_ids, np.arange(K))
    assert np.all(probes[0].reference[7] == 0.0)
    small = robot_probe(dataclasses.replace(tested[0], probe_policies=5), ctx)
    assert len(set(small.policy_ids)) == 5
    assert robot_probe(dataclasses.replace(tested[0], probe_path=None), ctx) is None
