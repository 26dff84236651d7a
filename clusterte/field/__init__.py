"""The field loop (issue #24): robots outside the simulator adapt with the fleet's model.

* :class:`FieldSessions` -- journaled adaptation sessions: open (pinned model version), act,
  observe, close (validated and ingested into the archive); a restarted service replays them.
* :class:`LocalPool`, :class:`DaskPool` -- where they plan: the service's process, or one
  actor per worker of a Dask cluster (``clusterte serve CONFIG --address``); behind a front,
  N worker processes (``--workers N``, :mod:`clusterte.field._front`).
* :func:`create_app` -- the HTTP service (FastAPI) around a pool, ``clusterte serve CONFIG``;
  ``/metrics`` in the Prometheus text format.
* :class:`FieldClient` -- a robot's HTTP client; :class:`RemoteSession` drives an episode over
  it exactly as :class:`~clusterte.adapt.AdaptationSession` does in process.

Exports load on first use, so that a process that needs only the light parts (the front of
``--workers N``, which plans nothing) does not import the planning stack.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

_EXPORTS = {
    "field_methods": "_common",
    "FieldError": "_common",
    "open_session_ids": "_common",
    "DaskPool": "_pool",
    "LocalPool": "_pool",
    "FieldClient": "_client",
    "FieldRequestError": "_client",
    "RemoteSession": "_client",
    "FieldSessions": "_sessions",
    "FieldSettings": "_sessions",
    "create_app": "_app",
}

__all__ = [
    "field_methods",
    "DaskPool",
    "FieldClient",
    "FieldError",
    "FieldRequestError",
    "FieldSessions",
    "FieldSettings",
    "LocalPool",
    "RemoteSession",
    "create_app",
    "open_session_ids",
]

if TYPE_CHECKING:
    from clusterte.field._app import create_app
    from clusterte.field._client import FieldClient, FieldRequestError, RemoteSession
    from clusterte.field._common import FieldError, field_methods, open_session_ids
    from clusterte.field._pool import DaskPool, LocalPool
    from clusterte.field._sessions import FieldSessions, FieldSettings


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module 'clusterte.field' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"clusterte.field.{_EXPORTS[name]}"), name)
    globals()[name] = value
    return value
