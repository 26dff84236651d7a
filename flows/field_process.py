"""What the field service's processes share (``clusterte serve``, its front and its workers),
light enough for the front and the workers, which do not import the pipeline's flows."""

from __future__ import annotations

import gc
import logging
import os
from pathlib import Path

__all__ = [
    "TOKEN_ENV",
    "freeze_startup_objects",
    "hold_state_dir",
    "run_http",
    "service_log",
    "token",
]

TOKEN_ENV = "CLUSTERTE_TOKEN"


def token() -> str | None:
    """The service's bearer token (``CLUSTERTE_TOKEN``), None when unset or empty."""
    return os.environ.get(TOKEN_ENV) or None


def service_log(label: str = "") -> logging.Logger:
    """The ``clusterte.field`` logger on stderr at INFO, its lines tagged with ``label``. Its
    own handler: importing Prefect configures the root logger, so basicConfig is a no-op."""
    log = logging.getLogger("clusterte.field")
    handler = logging.StreamHandler()
    tag = f" {label}" if label else ""
    handler.setFormatter(logging.Formatter(f"%(asctime)s{tag} %(levelname)s %(message)s"))
    log.addHandler(handler)
    log.setLevel(logging.INFO)
    log.propagate = False
    return log


def hold_state_dir(state_dir: Path):
    """The state directory's service lock, held (a ``filelock.FileLock``); exits saying what to
    do when another service holds it."""
    import filelock

    lock = filelock.FileLock(str(Path(state_dir) / "service.lock"))
    try:
        lock.acquire(timeout=0)
    except filelock.Timeout:
        raise SystemExit(
            f"another service already serves {state_dir}: stop it, or pass --state-dir for a "
            "second one"
        ) from None
    return lock


def freeze_startup_objects() -> int:
    """Collect, then move every object the process holds so far (its imports, settings and the
    fleet's context: a few hundred thousand) out of the cyclic garbage collector's reach; returns
    how many. Without it each full collection walked them all: 250 ms with 32
    ``proposed_hybrid`` sessions in one process (measured), a stall every request on that
    worker waited out. Objects made later (shared agents, sessions) are collected as usual."""
    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()


def run_http(app, host: str, port: int, ssl_keyfile: str | None, ssl_certfile: str | None) -> None:
    """Serve ``app`` until interrupted (HTTPS with a key and certificate), with the objects
    built so far frozen (:func:`freeze_startup_objects`)."""
    import uvicorn

    freeze_startup_objects()

    uvicorn.run(
        app,
        host=host,
        port=port,
        log_level="warning",
        ssl_keyfile=ssl_keyfile,
        ssl_certfile=ssl_certfile,
    )
