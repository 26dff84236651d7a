"""The field loop (issue #24): robots outside the simulator adapt with the fleet's model.

* :class:`FieldSessions` -- journaled adaptation sessions: open (pinned model version), act,
  observe, close (validated and ingested into the archive); a restarted service replays them.
* :func:`create_app` -- the HTTP service (FastAPI) around it, ``clusterte serve CONFIG``.
* :class:`FieldClient` -- a robot's HTTP client; :class:`RemoteSession` drives an episode over
  it exactly as :class:`~clusterte.adapt.AdaptationSession` does in process.
"""

from clusterte.field._app import create_app
from clusterte.field._client import FieldClient, FieldRequestError, RemoteSession
from clusterte.field._sessions import FIELD_METHODS, FieldError, FieldSessions, FieldSettings

__all__ = [
    "FIELD_METHODS",
    "FieldClient",
    "FieldError",
    "FieldRequestError",
    "FieldSessions",
    "FieldSettings",
    "RemoteSession",
    "create_app",
]
