"""The field loop (issue #24): robots outside the simulator adapt with the fleet's model.

* :class:`FieldSessions` -- journaled adaptation sessions: open (pinned model version), act,
  observe, close (validated and ingested into the archive); a restarted service replays them.
* :class:`LocalPool`, :class:`DaskPool` -- where they plan: the service's process, or one
  actor per worker of a Dask cluster (``clusterte serve CONFIG --workers N``).
* :func:`create_app` -- the HTTP service (FastAPI) around a pool, ``clusterte serve CONFIG``;
  ``/metrics`` in the Prometheus text format.
* :class:`FieldClient` -- a robot's HTTP client; :class:`RemoteSession` drives an episode over
  it exactly as :class:`~clusterte.adapt.AdaptationSession` does in process.
"""

from clusterte.field._app import create_app
from clusterte.field._client import FieldClient, FieldRequestError, RemoteSession
from clusterte.field._pool import DaskPool, LocalPool
from clusterte.field._sessions import (
    FIELD_METHODS,
    FieldError,
    FieldSessions,
    FieldSettings,
    open_session_ids,
)

__all__ = [
    "FIELD_METHODS",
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
