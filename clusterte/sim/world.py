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
"""

from __future__ import annotations

import math
import os
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np
import pybullet as pb

from clusterte.sim.conditions import ConditionSpec
from clusterte.sim.controller import N_SAMPLES, SMOOTHINGS, Smoothing, joint_table
from clusterte.sim.urdf import GEOMETRIES, Geometry, HexapodGeometry, hexapod_urdf, joint_name

START_HEIGHT = 0.2
SERVOS = ("position", "velocity")
PROTOCOLS = ("act_then_settle", "settle_then_act")
# The anchor's velocity servo: 1 / (pi * its 0.01-s control step) per second.
ANCHOR_SERVO_GAIN = 1 / (math.pi * 0.01)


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


def wrap_angle(a: float | np.ndarray) -> float | np.ndarray:
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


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
        self._apply_motor_condition(spec)

    def _apply_motor_condition(self, spec: ConditionSpec) -> None:
        effort = HexapodGeometry().effort * spec.motor_strength
        self._forces = np.where(np.isin(self._leg_of_row, spec.passive_legs), 0.0, effort)
        self._blocked = np.isin(self._leg_of_row, spec.blocked_legs)
        self._powered = self._forces > 0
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
        """
        c, s = self.client, self.settings
        robot = self._robot
        powered = [j for j, on in zip(self._joints, self._powered, strict=True) if on]
        forces = list(self._forces[self._powered])
        gains = [s.servo_gain * s.timestep] * len(powered)
        extra = {}
        if s.servo == "velocity" and powered:
            extra = {"velocityGains": [1.0] * len(powered)}
            for j, f in zip(powered, forces, strict=True):
                # The clamp persists in the motor; later array calls keep it.
                pb.setJointMotorControl2(
                    robot,
                    j,
                    pb.POSITION_CONTROL,
                    targetPosition=0.0,
                    force=f,
                    positionGain=gains[0],
                    velocityGain=1.0,
                    maxVelocity=s.servo_max_velocity,
                    physicsClientId=c,
                )
        last_col = -1
        for k in range(n):
            col = int(k * s.timestep * N_SAMPLES) % N_SAMPLES if ptable is not None else -2
            if col != last_col and powered:
                target = ptable[:, col] if col >= 0 else np.zeros(len(powered))
                pb.setJointMotorControlArray(
                    robot,
                    powered,
                    pb.POSITION_CONTROL,
                    targetPositions=target,
                    forces=forces,
                    positionGains=gains,
                    physicsClientId=c,
                    **extra,
                )
                last_col = col
            pb.stepSimulation(physicsClientId=c)
            if on_step is not None:
                on_step(step0 + k)
            if (step0 + k) % s.check_every == 0:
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
