"""What the field service's parts share without its planning stack (so that a front process,
which plans nothing, stays small): errors, quoting, the methods served, the state directory."""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any

from clusterte.methods import methods_where
from clusterte.model_store import ModelStore

__all__ = [
    "field_methods",
    "SESSION_KEY",
    "FieldError",
    "cut",
    "last_activity",
    "model_listing",
    "open_session_ids",
    "quote",
]


def field_methods() -> tuple[str, ...]:
    """Methods a field robot can adapt with: the registry's ``field`` entries (the simulated
    priors and the fleet's cluster model; the oracles need the robot's own outcome table, the
    attribution baselines models of the evaluation)."""
    return methods_where(lambda s: s.field)


#: A session id is ``<robot_id>-s<key>``; the key's form (a front routes by it).
SESSION_KEY = re.compile(r"[0-9a-f]{12}")

QUOTE_LIMIT = 48


def cut(text: str) -> str:
    """``text`` cut to :data:`QUOTE_LIMIT` characters, saying how long it was: an error names a
    bad value without echoing a multi-megabyte one into the answer and the log."""
    if len(text) <= QUOTE_LIMIT:
        return text
    return f"{text[:QUOTE_LIMIT]}... ({len(text)} characters)"


def quote(value) -> str:
    """``repr(value)``, :func:`cut` short."""
    return cut(repr(value))


class FieldError(Exception):
    """A request the service refuses; nothing changed. ``status`` is the HTTP status."""

    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status, self.message = status, message

    def __reduce__(self):  # crosses process boundaries (a Dask worker's answer)
        return type(self), (self.status, self.message)


def open_session_ids(state_dir: Path) -> list[str]:
    """Ids of the sessions journaled in ``state_dir`` and not closed."""
    root = Path(state_dir) / "sessions"
    if not root.is_dir():
        return []
    return sorted(
        e.name
        for e in os.scandir(root)
        if os.path.isfile(os.path.join(e.path, "open.json"))
        and not os.path.isfile(os.path.join(e.path, "closed.json"))
    )


def last_activity(folder: Path) -> float:
    """Wall-clock seconds of a session's last accepted request (its journal's mtime)."""
    times = [
        p.stat().st_mtime for p in (folder / "journal.jsonl", folder / "open.json") if p.exists()
    ]
    return max(times) if times else 0.0


def model_listing(models_root: Path) -> dict[str, Any]:
    """``GET /models``: the model store's complete versions, the one ``current`` names, and the
    methods served."""
    store = ModelStore(models_root)
    return {
        "store": str(models_root),
        "versions": store.versions(),
        "current": store.latest_version(),
        "methods": list(field_methods()),
    }
