"""Agents shared between field sessions, and what a session holds in memory of its own.

Every session of one method on one model version starts from the same prior: the same
components, the same GPs conditioned on the same pooled fleet observations. The service builds
that agent once (:class:`AgentTemplates`) and each session reads it until its robot observes a
first action (:class:`SharedAgent`); only then does the session copy the GPs' posterior state
(:meth:`clusterte.gp.GaussianProcess.copy` shares the read-only inputs and prior means). The
copy holds the template's values exactly, so a session decides what a session with its own
agent would, bit for bit; a session that never observed (a robot that died after its first
act) costs nothing but its log.
"""

from __future__ import annotations

import copy
import threading
from collections import OrderedDict
from collections.abc import Callable, Hashable, Set
from typing import Any

import numpy as np

from clusterte.adapt.agents import MixtureAgent

__all__ = ["AgentTemplates", "SharedAgent", "array_buffers", "fork_agent", "owned_nbytes"]


def fork_agent(agent: Any) -> Any:
    """An independent copy of ``agent`` for one robot.

    A :class:`MixtureAgent` shares its components, noise, prior weights and every GP's inputs
    (all read-only) with ``agent`` and copies each GP's posterior state; any other agent is
    deep-copied.
    """
    if not isinstance(agent, MixtureAgent):
        return copy.deepcopy(agent)
    new = copy.copy(agent)
    new.gps = [[gp.copy() for gp in gps] for gps in agent.gps]
    return new


class SharedAgent:
    """An agent that reads ``template`` until its first :meth:`observe`, then its own copy.

    Implements :class:`~clusterte.adapt.Agent` (and ``weights``); other attributes are the
    current agent's.
    """

    def __init__(
        self, template: Any, shared: Set[int] = frozenset(), objects: Set[int] = frozenset()
    ) -> None:
        self._template = template
        self._shared = shared  # ids of the template's buffers (alive while it is)
        self._objects = objects  # ids of the template's other objects: not walked again
        self._own: Any | None = None
        self._nbytes: int | None = 0  # None: measure again (an observe may have grown it)

    @property
    def forked(self) -> bool:
        """Whether this session holds its own copy (it observed an action)."""
        return self._own is not None

    @property
    def nbytes(self) -> int:
        """Bytes of this session's own arrays (0 before it forks); measured again only after
        an observe (an act changes nothing). The walk does not enter the template's objects
        (everything they reach is the template's): for ``proposed_hybrid`` it visits the
        fork's 174 GP copies, not the 58 components behind them."""
        if self._nbytes is None:
            objects = self._objects
            self._nbytes = owned_nbytes(self._own, self._shared, skip=lambda o: id(o) in objects)
        return self._nbytes

    @property
    def current(self) -> Any:
        return self._template if self._own is None else self._own

    def predict(self) -> tuple[np.ndarray, np.ndarray]:
        return self.current.predict()

    def weights(self) -> np.ndarray:
        return self.current.weights()

    def observe(self, policy_id: int, outcome: np.ndarray) -> None:
        if self._own is None:
            self._own = fork_agent(self._template)
        self._own.observe(policy_id, outcome)
        self._nbytes = None

    def __getattr__(self, name: str) -> Any:
        if name.startswith("__") or name in ("_template", "_shared", "_objects", "_own", "_nbytes"):
            raise AttributeError(name)
        return getattr(self.current, name)


class AgentTemplates:
    """One agent per key (method and model version), built on first use; the least recently
    used beyond ``capacity`` is dropped (sessions that read it keep it alive).

    Parameters
    ----------
    build : callable
        ``key -> agent``.
    capacity : int
        Templates kept.
    """

    def __init__(self, build: Callable[[Hashable], Any], capacity: int) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self._build, self.capacity = build, capacity
        self._lock = threading.Lock()
        self._agents: OrderedDict[Hashable, Any] = OrderedDict()
        self._buffers: dict[Hashable, frozenset[int]] = {}
        self._objects: dict[Hashable, frozenset[int]] = {}
        self._nbytes: dict[Hashable, int] = {}
        self.built = 0

    def get(self, key: Hashable) -> Any:
        """The template of ``key`` (built under this object's lock: two sessions opening at
        once build it once). Errors of ``build`` propagate; nothing is kept then."""
        return self._entry(key)[0]

    def session_agent(self, key: Hashable) -> SharedAgent:
        """A new session's agent: the template of ``key``, until the session observes."""
        return SharedAgent(*self._entry(key))

    def _entry(self, key: Hashable) -> tuple[Any, frozenset[int], frozenset[int]]:
        with self._lock:
            if key not in self._agents:
                agent = self._build(key)
                objects: set[int] = set()
                buffers = array_buffers(agent, seen=objects)
                for array in buffers.values():  # a write would reach every session: raise
                    array.setflags(write=False)
                self._agents[key] = agent
                self._buffers[key] = frozenset(buffers)
                self._objects[key] = frozenset(objects - {id(agent)})
                self._nbytes[key] = sum(a.nbytes for a in buffers.values())
                self.built += 1
                while len(self._agents) > self.capacity:
                    old, _ = self._agents.popitem(last=False)
                    del self._buffers[old], self._objects[old], self._nbytes[old]
            self._agents.move_to_end(key)
            return self._agents[key], self._buffers[key], self._objects[key]

    @property
    def nbytes(self) -> int:
        """Bytes of the templates' arrays."""
        with self._lock:
            return sum(self._nbytes.values())

    def __len__(self) -> int:
        return len(self._agents)


def array_buffers(
    obj: Any, skip: Callable[[Any], bool] = lambda o: False, seen: set[int] | None = None
) -> dict[int, np.ndarray]:
    """The numpy buffers reachable from ``obj`` by id (a view as its base), through
    attributes, lists, tuples, sets and dicts, not entering objects for which ``skip`` is
    true. ``seen``: a set that receives the ids of every object visited."""
    seen = set() if seen is None else seen
    buffers: dict[int, np.ndarray] = {}
    stack = [obj]
    while stack:
        o = stack.pop()
        if o is None or isinstance(o, str | bytes | int | float | bool) or id(o) in seen:
            continue
        seen.add(id(o))
        if isinstance(o, np.ndarray):
            while isinstance(o.base, np.ndarray):
                o = o.base
            buffers[id(o)] = o
        elif skip(o):
            continue
        elif isinstance(o, dict):
            stack.extend(o.values())
        elif isinstance(o, list | tuple | set | frozenset):
            stack.extend(o)
        elif hasattr(o, "__dict__"):
            stack.extend(vars(o).values())
    return buffers


def owned_nbytes(
    obj: Any, shared: Set[int] = frozenset(), skip: Callable[[Any], bool] = lambda o: False
) -> int:
    """Bytes of the numpy buffers reachable from ``obj`` (:func:`array_buffers`) but not in
    ``shared`` (ids of buffers someone else owns)."""
    return sum(a.nbytes for i, a in array_buffers(obj, skip).items() if i not in shared)
