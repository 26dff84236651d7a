"""A pybullet world holding one hexapod: reset-free or from-reset rollouts of one policy.

The world is persistent: consecutive :meth:`HexapodWorld.rollout` calls continue from where the
robot stopped (RTE's reset-free setting) unless :meth:`reset` is called. Each rollout runs the
policy for ``policy_duration`` seconds, then holds the neutral pose for ``settle_duration``.
"""

from __future__ import annotations

import math
import os
import tempfile
from dataclasses import dataclass

import numpy as np
import pybullet as pb

from clusterte.sim.conditions import ConditionSpec
from clusterte.sim.controller import N_SAMPLES, joint_table
from clusterte.sim.urdf import HexapodGeometry, hexapod_urdf, joint_name

START_HEIGHT = 0.2


@dataclass(frozen=True)
class SimSettings:
    # Chosen by benchmarks/sim.py: the fastest setting agreeing with the 1/240 s, 50-iteration
    # reference at r >= 0.95 in dx and dy on 200 random policies (0.984 / 0.954, 1.28x faster).
    timestep: float = 1 / 240
    solver_iterations: int = 30
    policy_duration: float = 3.0
    settle_duration: float = 1.0
    check_every: int = 10  # physics steps between flip / contact checks
    servo_gain: float = 10.0  # joint velocity per radian of position error (1/s)

    def __post_init__(self) -> None:
        if not 1 / 2000 <= self.timestep <= 1 / 50:
            raise ValueError(f"timestep {self.timestep} s is outside [1/2000, 1/50]")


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
        pb.setGravity(0, 0, -9.81, physicsClientId=c)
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
        text = hexapod_urdf(HexapodGeometry.for_condition(spec))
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
            pb.changeDynamics(self._robot, link, lateralFriction=1.0, physicsClientId=c)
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
    def rollout(self, params: np.ndarray) -> Rollout:
        """Run one policy (36 parameters) from the current state; returns its outcome."""
        table = joint_table(params)[self._rows]
        table[self._blocked] = 0.0
        return self._run(table)

    def rollout_from_reset(
        self, params: np.ndarray, pose: tuple[float, float, float] = (0.0, 0.0, 0.0)
    ) -> Rollout:
        self.reset(pose)
        return self.rollout(params)

    def _run(self, table: np.ndarray) -> Rollout:
        c, s = self.client, self.settings
        robot, joints = self._robot, self._joints
        powered = [j for j, on in zip(joints, self._powered, strict=True) if on]
        forces = list(self._forces[self._powered])
        ptable = table[self._powered]
        start = self.pose()
        n_policy = round(s.policy_duration / s.timestep)
        n_total = n_policy + round(s.settle_duration / s.timestep)
        flipped = body_contact = collision = False
        # pybullet's position motor drives the joint at kp * error / dt (clipped to the joint's
        # maximum velocity), so kp = servo_gain * dt is a velocity servo independent of dt.
        gains = [s.servo_gain * s.timestep] * len(powered)
        last_col = -1
        for step in range(n_total):
            col = int(step * s.timestep * N_SAMPLES) % N_SAMPLES if step < n_policy else -2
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
                )
                last_col = col
            pb.stepSimulation(physicsClientId=c)
            if step % s.check_every == 0:
                if self._up_z() < 0.0:
                    flipped = True
                if not body_contact and pb.getContactPoints(
                    robot, self._ground, -1, -1, physicsClientId=c
                ):
                    body_contact = True
                if self._wall_ids and not collision:
                    collision = any(
                        pb.getContactPoints(robot, w, physicsClientId=c) for w in self._wall_ids
                    )
        end = self.pose()
        flipped = flipped or self._up_z() < 0.0
        nonfinite = not all(math.isfinite(v) for v in end)
        if nonfinite:
            dx = dy = dyaw = float("nan")
        else:
            wx, wy = end[0] - start[0], end[1] - start[1]
            cy, sy = math.cos(start[2]), math.sin(start[2])
            dx, dy = cy * wx + sy * wy, -sy * wx + cy * wy
            dyaw = float(wrap_angle(end[2] - start[2]))
        return Rollout(dx, dy, dyaw, start, end, flipped, body_contact, nonfinite, collision)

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
