"""UCT planner with double progressive widening over a repertoire of walking policies.

This is the planning half of RTE (Chatzilygeroudis et al., 2018, "Reset-free Trial-and-Error
Learning for Robot Damage Recovery"): the robot stands at ``pose = (x, y, yaw)`` in a walled
arena with box obstacles and must reach ``target = (tx, ty)``.  An action is a repertoire policy
id ``a``; executing it moves the robot by a robot-frame displacement ``(dx, dy, dyaw)`` which the
learned model predicts as the independent Gaussian ``N(mean[a], var[a])`` per dimension.

The search is Monte-Carlo tree search with UCT and *double progressive widening* (DPW):

* a state node visited ``N`` times may have ``ceil(pw_action_k * N**pw_action_alpha)`` action
  children.  They are added in a goal-directed order from per-node batches of
  ``n_candidates`` policies whose predicted mean end points have the smallest distance-to-go
  among those whose mean move is collision-free, with ``n_random`` random policies
  interleaved; one ``O(K)`` vectorised ranking per batch, everything else per node is
  ``O(n_candidates)``.
* an action node tried ``n`` times may have ``ceil(pw_outcome_k * n**pw_outcome_alpha)``
  continuing outcome children.  Outcomes are drawn from the Gaussian in vectorised batches of
  ``outcome_samples``; the terminal ones (collision / reach) enter the action value in
  expectation (their empirical frequency times their reward), the non-terminal ones become
  the DPW outcome children (revisited least-visited first, i.e. uniformly, as they are i.i.d.
  draws).  This keeps collision risk from being missed by a handful of outcome children.

Rewards: ``reward_reach`` when the end point is within ``arena.target_radius`` of the target
(terminal), ``penalty_collision`` when the straight segment of the move leaves the arena or
touches an obstacle (terminal; the robot is a disc of radius ``arena.robot_radius``), otherwise
``-step_cost``.  Returns are discounted with ``gamma`` over a horizon of ``max_depth`` steps
(tree + rollout).  New outcome nodes are valued by a goal-directed epsilon-greedy rollout on
mean outcomes (the collision-free move with the smallest distance-to-go among ~``rollout_actions``
representative policies), ended by a leaf heuristic: the discounted return of walking the
remaining distance-to-go in typical long steps.

Distance-to-go is Euclidean in an empty arena and an obstacle-aware grid wavefront
(:class:`DistanceField`, cached per (arena, target), ~30 ms to build at 100x100 cells) when
there are obstacles, so the planner is not trapped behind them.

Everything is pure numpy + Python; all randomness comes from the ``numpy.random.Generator``
passed to :func:`plan`, so a plan is a deterministic function of the Generator's state.

Layout (private modules; import everything from ``clusterte.adapt.mcts``):

* ``_arena``: :class:`Arena` (walls, obstacles, collision checks) and :func:`compose`
  (pose composition; yaw wrapped by :func:`wrap_angle`, defined in ``clusterte._angles``).
* ``_distance``: :class:`DistanceField` and the cached :func:`distance_field`.
* ``_config``: :class:`MCTSConfig`.
* ``_search``: :func:`plan` (the tree search) and the one-step :func:`greedy_action`.

The decision-time benchmark lives in ``benchmarks/adapt.py``.
"""

from clusterte._angles import wrap_angle
from clusterte.adapt.mcts._arena import Arena, compose
from clusterte.adapt.mcts._config import MCTSConfig
from clusterte.adapt.mcts._distance import DistanceField, distance_field
from clusterte.adapt.mcts._search import greedy_action, plan

__all__ = [
    "Arena",
    "DistanceField",
    "MCTSConfig",
    "compose",
    "distance_field",
    "greedy_action",
    "plan",
    "wrap_angle",
]
