"""Adaptation: an agent (outcome model) and the MCTS planner walking the robot to targets.

* :class:`Agent` -- the protocol :func:`clusterte.adapt.episode.run_episode` needs
  (``name``, ``predict() -> (mean (K, 3), var (K, 3))``, ``observe(policy_id, outcome (3,))``).
* :mod:`clusterte.adapt.agents` -- :class:`MixtureAgent` (every method's agent) and the
  component builders.
* :class:`AdaptationSession` -- one robot's adaptation, simulated or in the field: ``act(pose,
  target) -> Decision``, ``observe(policy_id, outcome, start_pose, time)``, ``steps()``.
* :mod:`clusterte.adapt.mcts` -- :class:`Arena`, :class:`MCTSConfig`, :func:`plan`.
* :mod:`clusterte.adapt.episode` -- the arena task and the episode loop (imports the
  simulator, so it is not imported here).
* :mod:`clusterte.adapt.context` -- the picklable bundle of everything an agent needs, and
  the factory of each method's agent (the methods: :mod:`clusterte.methods`).
"""

from clusterte.adapt._agent import Agent
from clusterte.adapt._session import AdaptationSession, Decision, SessionError
from clusterte.adapt.agents import Component, MixtureAgent
from clusterte.adapt.mcts import Arena, MCTSConfig, plan

__all__ = [
    "AdaptationSession",
    "Agent",
    "Arena",
    "Component",
    "Decision",
    "MCTSConfig",
    "MixtureAgent",
    "SessionError",
    "plan",
]
