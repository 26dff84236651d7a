"""RTE's arena task: reach a sequence of targets, reset-free, one repertoire policy per action.

Every executed action is recorded (policy, predicted and observed outcome, poses, events);
that record is the robot's *experience*. Shapes: ``K`` policies, ``P`` policy parameters,
``T`` targets.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pandas as pd

from clusterte.adapt._agent import Agent
from clusterte.adapt._session import AdaptationSession
from clusterte.adapt.mcts import Arena, MCTSConfig
from clusterte.sim.world import HexapodWorld, Walls

__all__ = [
    "PROBE_AFTER",
    "ArenaTask",
    "ProbeSet",
    "arena_walls",
    "drive_episode",
    "run_episode",
    "sample_targets",
]

WALL_THICKNESS = 0.05
#: Action counts after which an episode scores its agent on the probe set (``probe_error``).
PROBE_AFTER = (0, 5, 10, 20)


@dataclass(frozen=True)
class ArenaTask:
    """One episode's task.

    Parameters
    ----------
    arena : Arena
    targets : array of shape (T, 2)
        Reached in order.
    max_actions_per_target : int
        Action budget per target.
    start_pose : tuple of 3 float, default=(0, 0, 0)
    """

    arena: Arena
    targets: np.ndarray  # (T, 2)
    max_actions_per_target: int
    start_pose: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class ProbeSet:
    """Fixed policies an agent's predictions are scored on, off its own choices (issue #22).

    The on-policy prediction error scores each method on the actions it chose, which favours a
    method that avoids policies it cannot predict; a probe set is the same for every method of
    a test case.

    Parameters
    ----------
    policy_ids : array of shape (n,)
        Distinct indices into the repertoire.
    reference : array of shape (n, 3)
        Their true outcomes on the test robot (its oracle table; non-finite: a zero move).
    """

    policy_ids: np.ndarray
    reference: np.ndarray

    def error(self, mean: np.ndarray) -> float:
        """Mean Euclidean (dx, dy) error of the predicted ``mean`` (K, 3) on the probe set."""
        d = mean[self.policy_ids, :2] - self.reference[:, :2]
        return float(np.hypot(d[:, 0], d[:, 1]).mean())


def arena_walls(arena: Arena, height: float = 0.5) -> Walls:
    """The arena's four walls and its obstacles as static boxes (cx, cy, hx, hy).

    Walls are 0.5 m high: at 0.15 m the 0.17 m tall robot climbed over them.

    Parameters
    ----------
    arena : Arena
    height : float, default=0.5

    Returns
    -------
    Walls
        ``4 + n_obstacles`` boxes.
    """
    t = WALL_THICKNESS
    cx, cy = (arena.xmin + arena.xmax) / 2, (arena.ymin + arena.ymax) / 2
    hx, hy = (arena.xmax - arena.xmin) / 2 + 2 * t, (arena.ymax - arena.ymin) / 2 + 2 * t
    boxes = (
        (arena.xmin - t, cy, t, hy),
        (arena.xmax + t, cy, t, hy),
        (cx, arena.ymin - t, hx, t),
        (cx, arena.ymax + t, hx, t),
        *arena.obstacles,
    )
    return Walls(boxes, height)


def sample_targets(
    arena: Arena, n: int, min_distance: float, rng: np.random.Generator, start=(0.0, 0.0)
) -> np.ndarray:
    """``n`` free targets, each at least ``min_distance`` from the previous one (or the start).

    Each target is drawn uniformly inside the walls (margin ``robot_radius + 0.1``) until it
    is far enough and collision-free (at most 1000 tries; then the last draw is kept).

    Parameters
    ----------
    arena : Arena
    n : int
    min_distance : float
    rng : numpy.random.Generator
    start : array-like of shape (2,), default=(0, 0)

    Returns
    -------
    ndarray of shape (n, 2)
    """
    margin = arena.robot_radius + 0.1
    out, prev = [], np.asarray(start, float)
    for _ in range(n):
        for _attempt in range(1000):
            p = np.array(
                [
                    rng.uniform(arena.xmin + margin, arena.xmax - margin),
                    rng.uniform(arena.ymin + margin, arena.ymax - margin),
                ]
            )
            if np.linalg.norm(p - prev) >= min_distance and not arena.collides(p[None])[0]:
                break
        out.append(p)
        prev = p
    return np.array(out).reshape(n, 2)


def _inside(arena: Arena, pose) -> tuple[float, float, float]:
    """``pose`` moved to the nearest point inside the walls (keeping its heading)."""
    m = arena.robot_radius + 0.05
    x = float(np.clip(pose[0], arena.xmin + m, arena.xmax - m))
    y = float(np.clip(pose[1], arena.ymin + m, arena.ymax - m))
    return (x, y, float(pose[2]))


def run_episode(
    world: HexapodWorld,
    params: np.ndarray,
    agent: Agent,
    task: ArenaTask,
    mcts: MCTSConfig,
    rng: np.random.Generator,
    on_step: Callable[[dict], None] | None = None,
    measure: Callable[[np.ndarray], np.ndarray] | None = None,
    probe: ProbeSet | None = None,
) -> pd.DataFrame:
    """Run the task with ``agent`` in ``world`` (reset-free); one row per executed action.

    Before each action the agent predicts every policy's outcome and :func:`plan` picks one;
    the rollout's outcome is observed, also when the robot flipped (then it is put back on its
    feet where it lies; the agent learns the displacement it measured). A target is reached when the robot ends within
    ``task.arena.target_radius`` of it; a target gets at most ``max_actions_per_target``
    actions.

    Parameters
    ----------
    world : HexapodWorld
    params : array of shape (K, P)
        Repertoire policies (the rows :func:`plan` indexes).
    agent : Agent
        Its optional ``weights()`` are logged.
    task : ArenaTask
    mcts : MCTSConfig
    rng : numpy.random.Generator
        The planner's randomness.
    on_step : callable, optional
        Called with each row (a dict) as it is recorded.
    measure : callable, optional
        The robot's odometry: true outcome (3,) -> the measured one the agent observes and the
        row records (``dx``, ``dy``, ``dyaw``); the poses stay the physics'. None: exact.
    probe : ProbeSet, optional
        Adds ``probe_error``: on the rows of steps :data:`PROBE_AFTER`, the error on the probe
        set of the prediction made before that step's action (after ``step`` actions); NaN on
        the others. It draws no random numbers: every other column is as without it.

    Returns
    -------
    DataFrame
        One row per action: ``step``, ``target_index``, ``target_x``, ``target_y``,
        ``policy_id``, ``pred_dx``, ``pred_dy``, ``pred_dyaw``, ``pred_sd_dx``,
        ``pred_sd_dy``, ``pred_sd_dyaw``, ``dx``, ``dy``, ``dyaw``, ``start_x``, ``start_y``, ``start_yaw``,
        ``end_x``, ``end_y``, ``end_yaw``, ``distance_before``, ``distance_after``,
        ``reached``, ``collision``, ``flipped``, ``valid``, ``time`` (simulated seconds),
        ``plan_seconds``, ``top_weight``, ``top_component``, ``weights`` (comma-separated),
        and ``probe_error`` with a ``probe``.
    """
    session = AdaptationSession(
        agent,
        params,
        task.arena,
        mcts,
        rng,
        probe_error=None if probe is None else probe.error,
        probe_steps=PROBE_AFTER,
    )
    return drive_episode(world, session, task, on_step, measure)


def drive_episode(
    world: HexapodWorld,
    session,
    task: ArenaTask,
    on_step: Callable[[dict], None] | None = None,
    measure: Callable[[np.ndarray], np.ndarray] | None = None,
) -> pd.DataFrame:
    """The simulated robot of :func:`run_episode`, asking ``session`` what to do.

    ``session`` is an :class:`~clusterte.adapt.AdaptationSession` in this process or a
    :class:`~clusterte.field.RemoteSession` on the field service: anything with its ``act`` and
    ``observe``. The robot executes each decision's controller parameters.

    Returns
    -------
    DataFrame
        The rows ``session.observe`` answered (:func:`run_episode`'s columns).
    """
    world.reset(task.start_pose)
    rows: list[dict] = []
    sim_time = 0.0
    duration = world.settings.policy_duration + world.settings.settle_duration
    for t_idx, target in enumerate(task.targets):
        for _ in range(task.max_actions_per_target):
            pose = np.array(world.pose())
            decision = session.act(pose, target, target_index=t_idx)
            roll = world.rollout(decision.params)
            end = np.array(roll.end_pose)
            hit = bool(roll.collision or task.arena.collides(end[None, :2])[0])
            # Flips are data: the agent learns where the action left the robot (a policy that
            # tumbles gets nowhere, or somewhere random, and the model must say so). A
            # non-finite rollout is a lost measurement: the session learns a zero move.
            observed = roll.outcome
            if measure is not None and not roll.nonfinite:
                observed = measure(observed)
            if roll.flipped or roll.nonfinite:
                # Reset-free, but a flipped robot is put back on its feet where it lies.
                safe = end if np.all(np.isfinite(end)) else pose
                world.reset(_inside(task.arena, safe))
                end = np.array(world.pose())
            elif not task.arena.inside(end[None, :2], margin=task.arena.robot_radius)[0]:
                world.reset(_inside(task.arena, end))  # thrown out of the arena: put back in
                end = np.array(world.pose())
            sim_time += duration
            row = session.observe(
                decision.policy_id,
                observed,
                pose,
                sim_time,
                end,
                collision=hit,
                flipped=bool(roll.flipped),
            )
            rows.append(row)
            if on_step is not None:
                on_step(row)
            if row["reached"]:
                break
    return pd.DataFrame(rows)
