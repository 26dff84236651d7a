"""Settings of the planner."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["MCTSConfig"]


@dataclass(frozen=True)
class MCTSConfig:
    """Settings of :func:`~clusterte.adapt.mcts.plan`.

    The search's size and discount default to the experiment configuration's (``mcts:``,
    :class:`clusterte.config.MCTSSettings`, which takes them from here). Rewards are in units of
    one reached target.

    Parameters
    ----------
    iterations : int, default=300
        UCT descents per decision.
    max_depth : int, default=6
        Total horizon (tree + rollout), in steps.
    c_uct : float, default=1.0
        UCT exploration constant.
    gamma : float, default=0.9
        Discount per step, in (0, 1].
    pw_action_k, pw_action_alpha : float, default=1.0, 0.5
        Progressive widening over actions: ``ceil(k * N**alpha)`` action children.
    pw_outcome_k, pw_outcome_alpha : float, default=1.0, 0.4
        Progressive widening over outcomes: ``ceil(k * n**alpha)`` outcome children.
    reward_reach : float, default=1.0
    penalty_collision : float, default=-5.0
    step_cost : float, default=0.02
    n_candidates : int, default=12
        Best policies by predicted end point per node (per batch).
    n_random : int, default=6
        Extra random policies per batch (interleaved).
    outcome_samples : int, default=32
        Outcome draws per (node, action) batch, checked vectorised.
    rollout_epsilon : float, default=0.05
        Probability that a rollout step picks a random (free) policy.
    rollout_actions : int, default=256
        Rollouts pick among about this many representative policies.
    rollout_noise : bool, default=False
        Rollouts follow mean outcomes (tree nodes always sample).
    segment_samples : int, default=4
        Collision checks along a move.
    geodesic : bool, default=True
        Obstacle-aware distance-to-go (grid wavefront, cached per target).
    leaf_heuristic : bool, default=True
        Value rollout ends by straight-line steps-to-go.
    time_budget_s : float, optional
        Wall-clock cap on the search.
    """

    iterations: int = 300
    max_depth: int = 6  # total horizon (tree + rollout), in steps
    c_uct: float = 1.0
    gamma: float = 0.9
    pw_action_k: float = 1.0
    pw_action_alpha: float = 0.5
    pw_outcome_k: float = 1.0
    pw_outcome_alpha: float = 0.4
    reward_reach: float = 1.0
    penalty_collision: float = -5.0
    step_cost: float = 0.02
    n_candidates: int = 12  # best policies by predicted end point per node (per batch)
    n_random: int = 6  # extra random policies per batch (interleaved)
    outcome_samples: int = 32  # outcome draws per (node, action) batch, checked vectorised
    rollout_epsilon: float = 0.05  # rollout picks a random (free) policy with this prob.
    rollout_actions: int = 256  # rollouts pick among ~this many representative policies
    rollout_noise: bool = False  # rollouts follow mean outcomes (tree nodes always sample)
    segment_samples: int = 4  # collision checks along a move
    geodesic: bool = True  # obstacle-aware distance-to-go (grid wavefront, cached per target)
    leaf_heuristic: bool = True  # value rollout ends by straight-line steps-to-go
    time_budget_s: float | None = None  # optional wall-clock cap on the search

    def __post_init__(self):
        if self.iterations < 1 or self.max_depth < 1:
            raise ValueError("iterations and max_depth must be >= 1")
        if not (0.0 < self.gamma <= 1.0):
            raise ValueError("gamma must be in (0, 1]")
        if self.n_candidates < 1 or self.n_random < 0 or self.segment_samples < 1:
            raise ValueError("n_candidates >= 1, n_random >= 0, segment_samples >= 1")
        if self.outcome_samples < 1:
            raise ValueError("outcome_samples must be >= 1")
