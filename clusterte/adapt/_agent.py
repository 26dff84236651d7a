"""The contract between an agent (an outcome model) and the episode loop."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

__all__ = ["Agent"]


@runtime_checkable
class Agent(Protocol):
    """What :func:`~clusterte.adapt.episode.run_episode` needs from an agent.

    An agent predicts the outcome ``(dx, dy, dyaw)`` of every one of the ``K`` repertoire
    policies and learns from the outcomes of the policies it executes. Every method's agent
    (:class:`~clusterte.adapt.agents.MixtureAgent`) implements it; any object with these
    members does (structural typing; ``isinstance(obj, Agent)`` checks that they exist).

    Optionally an agent also has ``weights() -> ndarray of shape (C,)``, its components'
    posterior probabilities; the episode log records them (``top_weight``,
    ``top_component``, ``weights``) and falls back to a single weight 1 without it.

    Attributes
    ----------
    name : str
        The method's name (e.g. ``"rte"``).
    """

    name: str

    def predict(self) -> tuple[np.ndarray, np.ndarray]:
        """Predictive mean and variance of every policy's outcome.

        Returns
        -------
        mean : ndarray of shape (K, 3)
        var : ndarray of shape (K, 3)
            Positive; includes the observation noise.
        """
        ...

    def observe(self, policy_id: int, outcome: np.ndarray) -> None:
        """Learn from one executed policy.

        Parameters
        ----------
        policy_id : int
            In ``[0, K)``.
        outcome : ndarray of shape (3,)
            Observed ``(dx, dy, dyaw)`` (:class:`~clusterte.adapt.agents.MixtureAgent`
            ignores one that is not finite).
        """
        ...
