"""A pybullet world holding one hexapod: reset-free or from-reset rollouts of one policy.

The world is persistent: consecutive :meth:`HexapodWorld.rollout` calls continue from where the
robot stopped (RTE's reset-free setting) unless :meth:`reset` is called. A rollout is one action,
with the same protocol from a reset and reset-free (``SimSettings.protocol``):

- ``"act_then_settle"`` (legacy): run the policy for ``policy_duration`` seconds, then hold the
  neutral pose for ``settle_duration``; measured from the action's start to the end of the hold.
  From a reset the policy starts while the robot drops from 0.2 m.
- ``"settle_then_act"`` (the anchor's): hold the neutral pose (zero parameters) for
  ``settle_duration``, then run the policy for ``policy_duration``; measured from the pose at the
  policy's start to its end, in the robot's frame at the policy's start.

The anchor is APROL's pybullet pexod (docs/anchor.md); ``ANCHOR_OPTIONS`` lists the settings
that make each of its differences, switchable one at a time. The defaults are the anchor's model;
``LEGACY_OPTIONS`` / ``SimSettings.legacy()`` give the robot of the first session.

``REALITY_FIELDS`` are the settings by which a deployed robot differs from the design-time
simulator (mass, joint damping, actuation delay, contact restitution / stiffness / damping; see
clusterte.sim.reality). Their defaults are the design simulator's robot and make no pybullet call.
"""

from __future__ import annotations

import math
import operator
import os
import tempfile
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np
import pybullet as pb

from clusterte._angles import wrap_angle
from clusterte.sim.conditions import ConditionSpec
from clusterte.sim.controller import N_SAMPLES, SMOOTHINGS, Smoothing, joint_table
from clusterte.sim.urdf import GEOMETRIES, Geometry, HexapodGeometry, hexapod_urdf, joint_name

START_HEIGHT = 0.2
SERVOS = ("position", "velocity")
PROTOCOLS = ("act_then_settle", "settle_then_act")
# The anchor's velocity servo: 1 / (pi * its 0.01-s control step) per second.
ANCHOR_SERVO_GAIN = 1 / (math.pi * 0.01)
# pybullet's jointDamping is an explicit torque (from the last step's velocity): with the
# pexod's light tibiae the powered joints' motion blows up (joint speeds at pybullet's 100 rad/s
# cap) above joint_damping * timestep ~ 4e-4 N m s^2/rad at unit mass_scale; the bound keeps a
# margin (measured at 1/120 and 1/480 s on intact, shortened and weak-motor legs).
JOINT_DAMPING_LIMIT = 2.5e-4


def joint_damping_is_stable(damping: float, timestep: float, mass_scale: float) -> bool:
    """The simulator's stability check of a joint damping (N m s/rad), what
    :class:`SimSettings` refuses otherwise: ``damping * timestep <= JOINT_DAMPING_LIMIT *
    mass_scale``."""
    return not damping * timestep > JOINT_DAMPING_LIMIT * mass_scale


def stable_joint_damping(
    damping: float, timestep: float, mass_scale: float, *, decimals: int | None = None
) -> float:
    """``damping`` clipped to the stability bound, ``JOINT_DAMPING_LIMIT * mass_scale /
    timestep``, so that it passes :func:`joint_damping_is_stable` (values below the bound are
    returned unchanged).

    The bound as computed can round above what the check accepts, so the clipped value steps
    down until the check holds: by one ulp (``decimals`` None: the largest float that passes,
    what a deployed robot's jittered damping is clipped to), or with the bound rounded down to
    ``decimals`` decimals and steps of ``10**-decimals`` (what a robustness draw records, whose
    dampings have 6 decimals).
    """
    limit = JOINT_DAMPING_LIMIT * mass_scale
    if decimals is None:
        damping = min(damping, limit / timestep)
        while not joint_damping_is_stable(damping, timestep, mass_scale):
            damping = math.nextafter(damping, 0.0)
        return damping
    scale = 10**decimals
    damping = min(damping, math.floor(limit / timestep * scale) / scale)
    while not joint_damping_is_stable(damping, timestep, mass_scale):
        damping = round(damping - 1 / scale, decimals)
    return damping


@dataclass(frozen=True)
class SimSettings:
    # Chosen by benchmarks/sim.py: the fastest setting agreeing with the 1/240 s, 50-iteration
    # reference at r >= 0.95 in dx and dy on 200 random policies (0.984 / 0.954, 1.28x faster).
    timestep: float = 1 / 240
    solver_iterations: int = 30
    policy_duration: float = 3.0
    settle_duration: float = 1.0
    check_every: int = 10  # physics steps between flip / contact checks
    servo_gain: float = ANCHOR_SERVO_GAIN  # joint velocity per radian of position error (1/s)
    # The anchor's model is the default, one difference from the legacy robot per field
    # (LEGACY_OPTIONS undoes them). Joint velocity servo of gain servo_gain (1/s) on the
    # position error, every physics step: "velocity" (the anchor's): the motor's target
    # velocity clipped at +/- servo_max_velocity, the joint's velocity not clamped; "position"
    # (legacy): the motor's velocity uncapped, the joint's own velocity clamped at 7 rad/s.
    # (See HexapodWorld._drive.)
    servo: Literal["position", "velocity"] = "velocity"
    servo_max_velocity: float = 7.0  # rad/s; the velocity servo's target clip
    link_friction: float = 0.5  # the robot's links (Bullet multiplies it with the ground's)
    geometry: Geometry = "pexod"  # segment shapes: see clusterte.sim.urdf
    protocol: Literal["act_then_settle", "settle_then_act"] = "settle_then_act"
    smoothing: Smoothing = "centred21"  # controller's square-wave smoothing: see controller
    gravity: float = 9.81  # m/s^2
    # Reality factors (REALITY_FIELDS; their defaults leave the robot as designed, bit for bit,
    # and issue no pybullet call). mass_scale multiplies the mass and inertia of every link of
    # the robot, base included (a condition's payload keeps its own mass). joint_damping: a
    # viscous torque -joint_damping * qdot (N m s / rad) on every joint: pybullet's jointDamping
    # on a powered joint (explicit, stable while joint_damping * timestep <= JOINT_DAMPING_LIMIT
    # * mass_scale), through its idle velocity motor on an unpowered one (see _drive).
    # actuation_delay: the controller's joint targets reach the motors this many control updates
    # late (an update is one sample of the 100-per-second joint table, so the delay is
    # actuation_delay / 100 s; see _drive). restitution: of the robot's links (the ground is then
    # given restitution 1, Bullet multiplies the two; contacts slower than Bullet's 0.2 m/s
    # restitution threshold never bounce). contact_stiffness (N/m) and contact_damping (N s/m):
    # a compliant contact on the robot's links instead of Bullet's rigid one; both or neither.
    mass_scale: float = 1.0
    joint_damping: float = 0.0
    actuation_delay: int = 0
    restitution: float = 0.0
    contact_stiffness: float | None = None
    contact_damping: float | None = None

    def __post_init__(self) -> None:
        if not 1 / 2000 <= self.timestep <= 1 / 50:
            raise ValueError(f"timestep {self.timestep} s is outside [1/2000, 1/50]")
        for name, allowed in (
            ("servo", SERVOS),
            ("geometry", GEOMETRIES),
            ("protocol", PROTOCOLS),
            ("smoothing", SMOOTHINGS),
        ):
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name} must be one of {allowed}, got {getattr(self, name)!r}")
        for name in ("servo_gain", "servo_max_velocity", "link_friction", "gravity"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if not self.solver_iterations >= 1:
            raise ValueError(f"solver_iterations must be >= 1, got {self.solver_iterations}")
        if not (math.isfinite(self.mass_scale) and 0.1 <= self.mass_scale <= 10):
            raise ValueError(f"mass_scale {self.mass_scale} is outside [0.1, 10]")
        if not (math.isfinite(self.joint_damping) and self.joint_damping >= 0):
            raise ValueError(
                f"joint_damping must be finite and >= 0 (N m s/rad), got {self.joint_damping}"
            )
        if not joint_damping_is_stable(self.joint_damping, self.timestep, self.mass_scale):
            raise ValueError(
                f"joint_damping {self.joint_damping} N m s/rad at timestep {self.timestep:.6g} s "
                "is unstable: pybullet applies it explicitly, so joint_damping * timestep must "
                f"be <= {JOINT_DAMPING_LIMIT:g} * mass_scale (here joint_damping <= "
                f"{JOINT_DAMPING_LIMIT * self.mass_scale / self.timestep:.3g})"
            )
        try:
            delay = operator.index(self.actuation_delay)
        except TypeError:
            delay = -1
        if not 0 <= delay <= 100:
            raise ValueError(
                "actuation_delay must be an integer number of control updates (1/100 s each) "
                f"in [0, 100], got {self.actuation_delay!r}"
            )
        object.__setattr__(self, "actuation_delay", delay)
        if not 0 <= self.restitution <= 1:
            raise ValueError(f"restitution must lie in [0, 1], got {self.restitution}")
        if (self.contact_stiffness is None) != (self.contact_damping is None):
            raise ValueError(
                "contact_stiffness and contact_damping go together: give both or neither, got "
                f"contact_stiffness={self.contact_stiffness}, "
                f"contact_damping={self.contact_damping}"
            )
        if self.contact_stiffness is not None:
            if not (math.isfinite(self.contact_stiffness) and self.contact_stiffness > 0):
                raise ValueError(
                    f"contact_stiffness must be positive (N/m), got {self.contact_stiffness}"
                )
            if not (math.isfinite(self.contact_damping) and self.contact_damping >= 0):
                raise ValueError(
                    f"contact_damping must be finite and >= 0 (N s/m), got {self.contact_damping}"
                )

    @property
    def actuation_delay_seconds(self) -> float:
        """The actuation delay in seconds: ``actuation_delay`` control updates of 1/100 s."""
        return self.actuation_delay / N_SAMPLES

    @classmethod
    def anchor(cls, *only: str, **overrides) -> SimSettings:
        """The legacy robot with the anchor's options: all of them (the defaults), or only the
        groups named in ``only`` (e.g. ``anchor("servo")``: the legacy robot, anchor servo)."""
        unknown = set(only) - set(ANCHOR_OPTIONS)
        if unknown:
            raise ValueError(f"unknown anchor options {sorted(unknown)}: {list(ANCHOR_OPTIONS)}")
        fields: dict = {}
        for group in ANCHOR_OPTIONS:
            fields |= (ANCHOR_OPTIONS if group in (only or ANCHOR_OPTIONS) else LEGACY_OPTIONS)[
                group
            ]
        return cls(**(fields | overrides))

    @classmethod
    def legacy(cls, **overrides) -> SimSettings:
        """The robot of the first session (before the anchor's model became the default)."""
        fields: dict = {}
        for group in LEGACY_OPTIONS.values():
            fields |= group
        return cls(**(fields | overrides))


# Each difference of the legacy robot from the anchor's, as the settings that remove it.
ANCHOR_OPTIONS: dict[str, dict] = {
    "servo": {"servo": "velocity", "servo_gain": ANCHOR_SERVO_GAIN, "servo_max_velocity": 7.0},
    "friction": {"link_friction": 0.5},
    "geometry": {"geometry": "pexod"},
    "protocol": {"protocol": "settle_then_act"},
    "smoothing": {"smoothing": "centred21"},
}

# The settings by which a deployed robot differs from the design simulator, beyond the physics
# (timestep, solver_iterations) and the robot's servo_gain and link_friction; not in SimConfig,
# set per robot by clusterte.sim.reality.RealityModel.
REALITY_FIELDS = (
    "mass_scale",
    "joint_damping",
    "actuation_delay",
    "restitution",
    "contact_stiffness",
    "contact_damping",
)

# The same groups, as the legacy robot had them.
LEGACY_OPTIONS: dict[str, dict] = {
    "servo": {"servo": "position", "servo_gain": 10.0, "servo_max_velocity": 7.0},
    "friction": {"link_friction": 1.0},
    "geometry": {"geometry": "legacy"},
    "protocol": {"protocol": "act_then_settle"},
    "smoothing": {"smoothing": "legacy"},
}


@dataclass(frozen=True)
class Rollout:
    """Outcome of one action: displacement in the robot's frame at the action's start."""

    dx: float
    dy: float
    dyaw: float
    start_pose: tuple[float, float, float]
    end_pose: tuple[float, float, float]
    flipped: bool
    body_contact: bool
    nonfinite: bool
    collision: bool

    @property
    def valid(self) -> bool:
        return not (self.flipped or self.nonfinite)

    @property
    def outcome(self) -> np.ndarray:
        return np.array([self.dx, self.dy, self.dyaw])


@dataclass
class _Flags:
    flipped: bool = False
    body_contact: bool = False
    collision: bool = False


@dataclass(frozen=True)
class Walls:
    """Static boxes (cx, cy, hx, hy) placed in the world: arena walls and obstacles."""

    boxes: tuple[tuple[float, float, float, float], ...] = ()
    height: float = 0.15


class HexapodWorld:
    """One pybullet client (DIRECT) with a ground, optional walls and the hexapod of ``spec``."""

    def __init__(
        self,
        spec: ConditionSpec | None = None,
        settings: SimSettings | None = None,
        walls: Walls | None = None,
    ):
        self.settings = settings or SimSettings()
        self.walls = walls or Walls()
        self.client = pb.connect(pb.DIRECT)
        self._spec: ConditionSpec | None = None
        self._robot = -1
        self._ground = -1
        self._wall_ids: list[int] = []
        self._build_world(spec or ConditionSpec())

    # --- construction ------------------------------------------------------------------------
    def _build_world(self, spec: ConditionSpec) -> None:
        c = self.client
        pb.resetSimulation(physicsClientId=c)
        pb.setGravity(0, 0, -self.settings.gravity, physicsClientId=c)
        pb.setPhysicsEngineParameter(
            fixedTimeStep=self.settings.timestep,
            numSolverIterations=self.settings.solver_iterations,
            deterministicOverlappingPairs=1,
            physicsClientId=c,
        )
        plane = pb.createCollisionShape(pb.GEOM_PLANE, physicsClientId=c)
        # Positive slope: uphill towards +x (the robot's initial heading).
        orientation = pb.getQuaternionFromEuler((0, -math.radians(spec.slope_deg), 0))
        self._ground = pb.createMultiBody(0, plane, baseOrientation=orientation, physicsClientId=c)
        pb.changeDynamics(self._ground, -1, lateralFriction=spec.friction, physicsClientId=c)
        self._wall_ids = []
        for cx, cy, hx, hy in self.walls.boxes:
            h = self.walls.height
            shape = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=(hx, hy, h), physicsClientId=c)
            z = self.ground_height(cx) + h
            self._wall_ids.append(
                pb.createMultiBody(0, shape, basePosition=(cx, cy, z), physicsClientId=c)
            )
        self._load_robot(spec)
        self._spec = spec
        self.reset()

    def _load_robot(self, spec: ConditionSpec) -> None:
        c = self.client
        text = hexapod_urdf(HexapodGeometry.for_condition(spec, self.settings.geometry))
        fd, path = tempfile.mkstemp(suffix=".urdf")
        try:
            with os.fdopen(fd, "w") as f:
                f.write(text)
            self._robot = pb.loadURDF(
                path, (0, 0, START_HEIGHT), flags=pb.URDF_USE_INERTIA_FROM_FILE, physicsClientId=c
            )
        finally:
            os.unlink(path)
        names = {
            pb.getJointInfo(self._robot, j, physicsClientId=c)[1].decode(): j
            for j in range(pb.getNumJoints(self._robot, physicsClientId=c))
        }
        rows, joints = [], []
        for leg in range(6):
            if leg in spec.missing_legs:
                continue
            for j in range(3):
                rows.append(3 * leg + j)
                joints.append(names[joint_name(leg, j)])
        self._rows = np.array(rows)
        self._joints = joints
        self._leg_of_row = self._rows // 3
        for link in range(-1, pb.getNumJoints(self._robot, physicsClientId=c)):
            pb.changeDynamics(
                self._robot, link, lateralFriction=self.settings.link_friction, physicsClientId=c
            )
        if self.settings.servo == "position":
            for j in joints:
                pb.changeDynamics(
                    self._robot, j, maxJointVelocity=HexapodGeometry().velocity, physicsClientId=c
                )
        # Disable the default velocity motors so passive legs really are unpowered.
        pb.setJointMotorControlArray(
            self._robot, joints, pb.VELOCITY_CONTROL, forces=[0.0] * len(joints), physicsClientId=c
        )
        self._apply_reality(names)
        self._apply_motor_condition(spec)

    def _apply_reality(self, names: dict[str, int]) -> None:
        """The reality factors of ``settings`` (REALITY_FIELDS): no call at their defaults."""
        c, s, robot = self.client, self.settings, self._robot
        links = range(-1, len(names))  # the base and every link (one joint each)
        if s.mass_scale != 1.0:
            payload = names.get("payload_mount")
            for link in links:
                if link == payload:  # the condition's load, not the robot's build
                    continue
                info = pb.getDynamicsInfo(robot, link, physicsClientId=c)
                pb.changeDynamics(
                    robot,
                    link,
                    mass=info[0] * s.mass_scale,
                    localInertiaDiagonal=[v * s.mass_scale for v in info[2]],
                    physicsClientId=c,
                )
        if s.restitution != 0.0:
            for link in links:
                pb.changeDynamics(robot, link, restitution=s.restitution, physicsClientId=c)
            pb.changeDynamics(self._ground, -1, restitution=1.0, physicsClientId=c)
        if s.contact_stiffness is not None:
            for link in links:
                pb.changeDynamics(
                    robot,
                    link,
                    contactStiffness=s.contact_stiffness,
                    contactDamping=s.contact_damping,
                    physicsClientId=c,
                )

    def _apply_motor_condition(self, spec: ConditionSpec) -> None:
        effort = HexapodGeometry().effort * spec.motor_strength
        self._forces = np.where(np.isin(self._leg_of_row, spec.passive_legs), 0.0, effort)
        self._blocked = np.isin(self._leg_of_row, spec.blocked_legs)
        self._powered = self._forces > 0
        if self.settings.joint_damping != 0.0:
            # Explicit damping on the powered joints; an unpowered one (whose explicit damping
            # diverges far sooner) is damped through its velocity motor in _drive.
            for j, on in zip(self._joints, self._powered, strict=True):
                pb.changeDynamics(
                    self._robot,
                    j,
                    jointDamping=self.settings.joint_damping if on else 0.0,
                    physicsClientId=self.client,
                )
        # A joint keeps its last motor command: one powered under the previous condition of a
        # reused model would still drive a now passive leg (results then depended on which
        # condition a worker process ran before). Switch every unpowered motor off explicitly.
        unpowered = [j for j, on in zip(self._joints, self._powered, strict=True) if not on]
        if unpowered:
            pb.setJointMotorControlArray(
                self._robot,
                unpowered,
                pb.VELOCITY_CONTROL,
                forces=[0.0] * len(unpowered),
                physicsClientId=self.client,
            )

    def set_condition(self, spec: ConditionSpec) -> None:
        """Switch to ``spec``, reusing the loaded model when the body is unchanged."""
        old = self._spec
        if (
            old is not None
            and old.model_key() == spec.model_key()
            and old.slope_deg == spec.slope_deg
        ):
            pb.changeDynamics(
                self._ground, -1, lateralFriction=spec.friction, physicsClientId=self.client
            )
            self._apply_motor_condition(spec)
            self._spec = spec
            self.reset()
        else:
            self._build_world(spec)

    @property
    def spec(self) -> ConditionSpec:
        assert self._spec is not None
        return self._spec

    def ground_height(self, x: float) -> float:
        return math.tan(math.radians(self._spec.slope_deg if self._spec else 0.0)) * x

    # --- state -------------------------------------------------------------------------------
    def reset(self, pose: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> None:
        """Put the robot upright at ``pose`` (x, y, yaw), neutral joints, at rest."""
        x, y, yaw = pose
        c = self.client
        z = self.ground_height(x) + START_HEIGHT
        pb.resetBasePositionAndOrientation(
            self._robot, (x, y, z), pb.getQuaternionFromEuler((0, 0, yaw)), physicsClientId=c
        )
        pb.resetBaseVelocity(self._robot, (0, 0, 0), (0, 0, 0), physicsClientId=c)
        for j in self._joints:
            pb.resetJointState(self._robot, j, 0.0, 0.0, physicsClientId=c)
        # The targets in flight to the motors (actuation_delay): the neutral pose after a reset.
        n_powered = int(self._powered.sum())
        self._in_flight = deque(np.zeros(n_powered) for _ in range(self.settings.actuation_delay))

    def pose(self) -> tuple[float, float, float]:
        pos, orn = pb.getBasePositionAndOrientation(self._robot, physicsClientId=self.client)
        yaw = pb.getEulerFromQuaternion(orn)[2]
        return (pos[0], pos[1], yaw)

    def _up_z(self) -> float:
        _, orn = pb.getBasePositionAndOrientation(self._robot, physicsClientId=self.client)
        return pb.getMatrixFromQuaternion(orn)[8]

    # --- rollouts ----------------------------------------------------------------------------
    def rollout(self, params: np.ndarray, on_step: Callable[[int], None] | None = None) -> Rollout:
        """Run one policy (36 parameters) from the current state; returns its outcome.

        ``on_step(step)``, if given, is called after every physics step of the action (the
        settle's and the policy's, numbered from 0), e.g. to take pictures.
        """
        table = joint_table(params, self.settings.smoothing)[self._rows]
        table[self._blocked] = 0.0
        return self._run(table, on_step)

    def rollout_from_reset(
        self, params: np.ndarray, pose: tuple[float, float, float] = (0.0, 0.0, 0.0)
    ) -> Rollout:
        self.reset(pose)
        return self.rollout(params)

    def _run(self, table: np.ndarray, on_step: Callable[[int], None] | None = None) -> Rollout:
        s = self.settings
        ptable = table[self._powered]
        n_policy = round(s.policy_duration / s.timestep)
        n_settle = round(s.settle_duration / s.timestep)
        flags = _Flags()
        if s.protocol == "settle_then_act":
            self._drive(None, n_settle, 0, flags, on_step)
            start = self.pose()
            self._drive(ptable, n_policy, n_settle, flags, on_step)
        else:
            start = self.pose()
            self._drive(ptable, n_policy, 0, flags, on_step)
            self._drive(None, n_settle, n_policy, flags, on_step)
        end = self.pose()
        flipped = flags.flipped or self._up_z() < 0.0
        nonfinite = not all(math.isfinite(v) for v in end)
        if nonfinite:
            dx = dy = dyaw = float("nan")
        else:
            wx, wy = end[0] - start[0], end[1] - start[1]
            cy, sy = math.cos(start[2]), math.sin(start[2])
            dx, dy = cy * wx + sy * wy, -sy * wx + cy * wy
            dyaw = float(wrap_angle(end[2] - start[2]))
        return Rollout(
            dx, dy, dyaw, start, end, flipped, flags.body_contact, nonfinite, flags.collision
        )

    def _drive(
        self,
        ptable: np.ndarray | None,
        n: int,
        step0: int,
        flags: _Flags,
        on_step: Callable[[int], None] | None = None,
    ) -> None:
        """``n`` physics steps following ``ptable`` (powered rows; None: hold the neutral pose).

        Column ``floor(100 t) mod 100`` of the table applies at time t since this phase's
        start; ``step0`` (steps already run in this rollout) keeps the flip / contact checks
        on one grid across phases.

        Both servos use pybullet's position motor, which inside every physics step drives the
        joint at velocity kp * error / dt (kd = 1): with kp = servo_gain * dt that is a velocity
        servo of gain servo_gain, independent of dt. The "velocity" servo (the anchor's law,
        clip(servo_gain * error, +/- servo_max_velocity), recomputed every step) also sets the
        motor's velocity clamp; benchmarks/anchor.py (4) checks it against the anchor's own
        way (velocity motors set from the joint positions before every step): the same outcomes
        to the level of contact chaos, with two API calls per target change, not per step.

        ``actuation_delay = d > 0``: a control update is one tick of the 100-per-second
        column grid (``floor(100 t)``, in the holds too, whose command is the neutral pose);
        at every update the controller's command enters a FIFO of ``d`` entries and the motors
        get the command of ``d`` updates earlier (``d / 100`` s). The FIFO persists across
        phases and reset-free rollouts; :meth:`reset` fills it with the neutral pose.

        ``joint_damping > 0``: before every step each unpowered joint's velocity motor (off
        otherwise) gets target velocity 0 and force cap ``joint_damping * |qdot|``, a viscous
        damper that, unlike pybullet's explicit jointDamping, cannot reverse the joint's motion.
        """
        c, s = self.client, self.settings
        robot = self._robot
        powered = [j for j, on in zip(self._joints, self._powered, strict=True) if on]
        forces = list(self._forces[self._powered])
        gains = [s.servo_gain * s.timestep] * len(powered)
        extra = self._clamp_velocities(powered, forces, gains[0]) if powered else {}
        last_col = last_tick = -1
        delayed = s.actuation_delay > 0
        unpowered = [j for j, on in zip(self._joints, self._powered, strict=True) if not on]
        damped = unpowered if s.joint_damping > 0 else []
        for k in range(n):
            if damped:
                # Viscous damping of the unpowered joints, implicitly: a velocity motor towards
                # rest whose force cap is joint_damping * |qdot| (it cannot overshoot rest).
                qdot = [st[1] for st in pb.getJointStates(robot, damped, physicsClientId=c)]
                pb.setJointMotorControlArray(
                    robot,
                    damped,
                    pb.VELOCITY_CONTROL,
                    targetVelocities=[0.0] * len(damped),
                    forces=[s.joint_damping * abs(v) for v in qdot],
                    physicsClientId=c,
                )
            if delayed:
                # The controller's 100-per-second command stream (the hold's too) goes through
                # a FIFO of actuation_delay updates, kept across phases and rollouts (reset()
                # fills it with the neutral pose); the motors get its oldest entry.
                tick = int(k * s.timestep * N_SAMPLES)
                if tick != last_tick and powered:
                    for t in range(last_tick + 1, tick + 1):  # every update, none skipped
                        cmd = (
                            ptable[:, t % N_SAMPLES]
                            if ptable is not None
                            else np.zeros(len(powered))
                        )
                        self._in_flight.append(cmd)
                        target = self._in_flight.popleft()
                    self._send_targets(powered, target, forces, gains, extra)
                last_tick = tick
            else:
                col = int(k * s.timestep * N_SAMPLES) % N_SAMPLES if ptable is not None else -2
                if col != last_col and powered:
                    target = ptable[:, col] if col >= 0 else np.zeros(len(powered))
                    self._send_targets(powered, target, forces, gains, extra)
                    last_col = col
            pb.stepSimulation(physicsClientId=c)
            if on_step is not None:
                on_step(step0 + k)
            if (step0 + k) % s.check_every == 0:
                self._check(flags)

    def _clamp_velocities(self, powered: list[int], forces: list, gain: float) -> dict:
        """The "velocity" servo's clamp on every powered joint (it persists in the motor; later
        array calls keep it) and the extra arguments of those calls; ``{}`` for "position"."""
        s = self.settings
        if s.servo != "velocity":
            return {}
        for j, f in zip(powered, forces, strict=True):
            pb.setJointMotorControl2(
                self._robot,
                j,
                pb.POSITION_CONTROL,
                targetPosition=0.0,
                force=f,
                positionGain=gain,
                velocityGain=1.0,
                maxVelocity=s.servo_max_velocity,
                physicsClientId=self.client,
            )
        return {"velocityGains": [1.0] * len(powered)}

    def _check(self, flags: _Flags) -> None:
        """Flip, body-contact and wall checks of the current physics step into ``flags``."""
        c, robot = self.client, self._robot
        if self._up_z() < 0.0:
            flags.flipped = True
        if not flags.body_contact and pb.getContactPoints(
            robot, self._ground, -1, -1, physicsClientId=c
        ):
            flags.body_contact = True
        if self._wall_ids and not flags.collision:
            flags.collision = any(
                pb.getContactPoints(robot, w, physicsClientId=c) for w in self._wall_ids
            )

    def _send_targets(
        self, joints: list[int], target: np.ndarray, forces: list, gains: list, extra: dict
    ) -> None:
        """Set the position motors of ``joints`` to ``target`` (rad, one per joint)."""
        pb.setJointMotorControlArray(
            self._robot,
            joints,
            pb.POSITION_CONTROL,
            targetPositions=target,
            forces=forces,
            positionGains=gains,
            physicsClientId=self.client,
            **extra,
        )

    def bare_steps(self, n: int) -> None:
        """``n`` physics steps with no control calls (the benchmark's reference loop)."""
        for _ in range(n):
            pb.stepSimulation(physicsClientId=self.client)

    def close(self) -> None:
        if self.client >= 0:
            pb.disconnect(physicsClientId=self.client)
            self.client = -1

    def __enter__(self) -> HexapodWorld:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
