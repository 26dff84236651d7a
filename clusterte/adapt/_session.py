"""One robot's online adaptation, independent of who moves the robot (issue #24).

A session holds the agent (the method's outcome model), the planner's generator and the log of
executed actions. The robot, simulated or real, asks it what to do next (:meth:`act`) and tells
it what happened (:meth:`observe`); :func:`clusterte.adapt.episode.run_episode` is the simulator
driving a session, an HTTP service is a field robot driving one.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import pandas as pd

from clusterte.adapt._agent import Agent
from clusterte.adapt.mcts import Arena, MCTSConfig, plan

__all__ = ["AdaptationSession", "Decision", "SessionError"]


class SessionError(ValueError):
    """A request the session cannot take in its state (nothing changed)."""


@dataclass(frozen=True)
class Decision:
    """The action the session chose, and what it predicted for it.

    Attributes
    ----------
    step : int
        Index of this action in the session (0, 1, ...).
    target_index : int
    policy_id : int
        Row of the repertoire.
    params : ndarray of shape (P,)
        The policy's controller parameters.
    mean : ndarray of shape (3,)
        Predicted outcome ``(dx, dy, dyaw)`` in the robot frame at the action's start.
    sd : ndarray of shape (3,)
        Its predictive standard deviation (observation noise included).
    plan_seconds : float
        Wall-clock time of the planning.
    """

    step: int
    target_index: int
    policy_id: int
    params: np.ndarray
    mean: np.ndarray
    sd: np.ndarray
    plan_seconds: float


@dataclass(frozen=True)
class _Pending:
    decision: Decision
    pose: np.ndarray  # (3,)
    target: np.ndarray  # (2,)
    probe_error: float


def _vector(name: str, value, n: int) -> np.ndarray:
    v = np.asarray(value, dtype=np.float64)
    if v.shape != (n,):
        raise SessionError(f"{name} must have {n} values, got shape {v.shape}")
    return v


def _end_pose(start: np.ndarray, measured: np.ndarray, lost: bool, end_pose) -> np.ndarray:
    """The given ``end_pose``, or by default ``start`` moved by the outcome (none if lost)."""
    if end_pose is None:
        c, s = math.cos(start[2]), math.sin(start[2])
        move = np.zeros(3) if lost else measured
        return start + np.array([c * move[0] - s * move[1], s * move[0] + c * move[1], move[2]])
    return _vector("end_pose", end_pose, 3)


class AdaptationSession:
    """Plan with an agent, learn from what the robot measured, keep the log.

    Parameters
    ----------
    agent : Agent
        The method's outcome model (its optional ``weights()`` are logged).
    params : array of shape (K, P)
        The repertoire's controller parameters (the rows :func:`plan` indexes).
    arena : Arena
        Walls, obstacles and target radius (a target is reached within it).
    mcts : MCTSConfig
    rng : numpy.random.Generator
        The planner's randomness; its state advances with every :meth:`act`.
    probe_error : callable, optional
        ``mean (K, 3) -> float``, evaluated on each prediction of a step in ``probe_steps``
        (the rows' ``probe_error``; NaN on the others). It must draw no random numbers.
    probe_steps : tuple of int, default=()
    """

    def __init__(
        self,
        agent: Agent,
        params: np.ndarray,
        arena: Arena,
        mcts: MCTSConfig,
        rng: np.random.Generator,
        probe_error=None,
        probe_steps: tuple[int, ...] = (),
    ) -> None:
        self.agent = agent
        self.params = np.asarray(params)
        self.arena = arena
        self.mcts = mcts
        self.rng = rng
        self._probe_error = probe_error
        self._probe_steps = tuple(probe_steps)
        self._rows: list[dict] = []
        self._pending: _Pending | None = None
        self._target: np.ndarray | None = None
        self._target_index = -1
        self._reached = False

    @property
    def n_policies(self) -> int:
        return int(self.params.shape[0])

    @property
    def n_steps(self) -> int:
        """Actions observed so far."""
        return len(self._rows)

    @property
    def pending(self) -> Decision | None:
        """The action chosen by the last :meth:`act` and not yet observed."""
        return None if self._pending is None else self._pending.decision

    def act(self, pose, target, target_index: int | None = None) -> Decision:
        """Choose the next policy for a robot at ``pose`` heading for ``target``.

        Parameters
        ----------
        pose : array-like of shape (3,)
            ``(x, y, yaw)`` in the arena, finite.
        target : array-like of shape (2,)
            Finite, inside the arena.
        target_index : int, optional
            Which target of the task this is; by default the index advances when the target
            differs from the previous action's or that action reached it.

        Raises
        ------
        SessionError
            An action is pending (observe it first), or a bad pose or target.
        """
        if self._pending is not None:
            raise SessionError(
                f"action {self._pending.decision.step} (policy "
                f"{self._pending.decision.policy_id}) is not observed yet: observe it first"
            )
        p = _vector("pose", pose, 3)
        g = _vector("target", target, 2)
        if not (np.isfinite(p).all() and np.isfinite(g).all()):
            raise SessionError("pose and target must be finite")
        if not self.arena.inside(g[None], margin=0.0)[0]:
            raise SessionError(f"target {g.tolist()} lies outside the arena")
        if target_index is None:
            new = self._target is None or self._reached or not np.array_equal(g, self._target)
            target_index = self._target_index + 1 if new else self._target_index
        mean, var = self.agent.predict()
        t0 = time.perf_counter()
        a = int(plan(p, g, mean, var, self.arena, self.mcts, self.rng))
        plan_s = time.perf_counter() - t0
        probe = math.nan
        if self._probe_error is not None and self.n_steps in self._probe_steps:
            probe = float(self._probe_error(mean))
        decision = Decision(
            step=self.n_steps,
            target_index=int(target_index),
            policy_id=a,
            params=self.params[a],
            mean=np.asarray(mean[a], dtype=np.float64).copy(),
            sd=np.sqrt(np.asarray(var[a], dtype=np.float64)),
            plan_seconds=plan_s,
        )
        self._pending = _Pending(decision, p, g, probe)
        self._target, self._target_index = g, int(target_index)
        return decision

    def observe(
        self,
        policy_id: int,
        outcome,
        start_pose,
        time: float,
        end_pose=None,
        *,
        collision: bool = False,
        flipped: bool = False,
    ) -> dict:
        """Learn from the executed action and log it.

        Parameters
        ----------
        policy_id : int
            Must be the pending action's.
        outcome : array-like of shape (3,)
            Measured ``(dx, dy, dyaw)`` in the robot frame at the action's start. Non-finite:
            the measurement was lost and the robot put back where it started; the agent learns
            a zero move and the log keeps the non-finite values (an upload drops the row).
        start_pose : array-like of shape (3,)
            Where the action started: the pose :meth:`act` planned from.
        time : float
            Seconds since the session's start at the action's end.
        end_pose : array-like of shape (3,), optional
            Where the robot is now; by default ``start_pose`` moved by ``outcome``.
        collision, flipped : bool
            What the robot detected during the action.

        Returns
        -------
        dict
            The step's row (the columns of :func:`clusterte.adapt.episode.run_episode`).

        Raises
        ------
        SessionError
            No pending action, another policy, another start pose, or bad values.
        """
        pending, start = self._check_pending(policy_id, start_pose)
        measured = _vector("outcome", outcome, 3)
        lost = not np.isfinite(measured).all()
        end = _end_pose(start, measured, lost, end_pose)
        if not (np.isfinite(end).all() and math.isfinite(time)):
            raise SessionError("end_pose and time must be finite")
        d = pending.decision
        self.agent.observe(d.policy_id, np.zeros(3) if lost else measured)
        self._pending = None
        row = self._step_row(pending, measured, start, end, time, collision, flipped, lost)
        if self._probe_error is not None:
            row["probe_error"] = pending.probe_error
        self._rows.append(row)
        self._reached = row["reached"]
        return row

    def _check_pending(self, policy_id: int, start_pose) -> tuple[_Pending, np.ndarray]:
        """The pending action and the checked start pose, or a :class:`SessionError`."""
        pending = self._pending
        if pending is None:
            raise SessionError("observe without act: no action is pending")
        if int(policy_id) != pending.decision.policy_id:
            raise SessionError(
                f"policy {policy_id} was not chosen: the pending action is policy "
                f"{pending.decision.policy_id}"
            )
        start = _vector("start_pose", start_pose, 3)
        if not np.array_equal(start, pending.pose):
            raise SessionError(
                f"start_pose {start.tolist()} differs from the pose act planned from "
                f"{pending.pose.tolist()}"
            )
        return pending, start

    def _step_row(
        self,
        pending: _Pending,
        measured: np.ndarray,
        start: np.ndarray,
        end: np.ndarray,
        at: float,
        collision: bool,
        flipped: bool,
        lost: bool,
    ) -> dict:
        """The log row of the observed action (without ``probe_error``)."""
        d = pending.decision
        target = pending.target
        d_before = float(np.linalg.norm(start[:2] - target))
        d_after = float(np.linalg.norm(end[:2] - target))
        reached = d_after <= self.arena.target_radius
        w = self.agent.weights() if hasattr(self.agent, "weights") else np.ones(1)
        return {
            "step": d.step,
            "target_index": d.target_index,
            "target_x": float(target[0]),
            "target_y": float(target[1]),
            "policy_id": d.policy_id,
            "pred_dx": float(d.mean[0]),
            "pred_dy": float(d.mean[1]),
            "pred_dyaw": float(d.mean[2]),
            "pred_sd_dx": float(d.sd[0]),
            "pred_sd_dy": float(d.sd[1]),
            "pred_sd_dyaw": float(d.sd[2]),
            "dx": float(measured[0]),
            "dy": float(measured[1]),
            "dyaw": float(measured[2]),
            "start_x": float(start[0]),
            "start_y": float(start[1]),
            "start_yaw": float(start[2]),
            "end_x": float(end[0]),
            "end_y": float(end[1]),
            "end_yaw": float(end[2]),
            "distance_before": d_before,
            "distance_after": d_after,
            "reached": reached,
            "collision": bool(collision),
            "flipped": bool(flipped),
            "valid": not (flipped or lost),
            "time": float(at),
            "plan_seconds": d.plan_seconds,
            "top_weight": float(w.max()),
            "top_component": int(np.argmax(w)),
            "weights": ",".join(f"{x:.4f}" for x in w),
        }

    def steps(self) -> pd.DataFrame:
        """The log: one row per observed action (columns of :meth:`observe`'s row)."""
        return pd.DataFrame(self._rows)
