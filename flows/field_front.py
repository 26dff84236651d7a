"""The front of ``clusterte serve CONFIG --workers N``: ``clusterte serve`` computes the
settings, starts this in its place (``exec``: the pipeline's modules it imported leave memory)
and this starts the workers (:mod:`flows.field_worker`) and redirects robots to them.
Not started by hand."""

from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--settings", required=True, help="the FieldSettings pickle for the workers")
    ap.add_argument("--state-dir", required=True)
    ap.add_argument("--models-root", required=True)
    ap.add_argument("--workers", type=int, required=True)
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, required=True)
    ap.add_argument("--ssl-keyfile")
    ap.add_argument("--ssl-certfile")
    args = ap.parse_args(argv)

    import filelock
    import uvicorn

    from clusterte.field._front import WorkerProcesses, create_front_app

    state_dir = Path(args.state_dir)
    lock = filelock.FileLock(str(state_dir / "service.lock"))
    try:
        lock.acquire(timeout=0)
    except filelock.Timeout:
        raise SystemExit(f"another service already serves {state_dir}") from None
    log = logging.getLogger("clusterte.field")
    handler = logging.StreamHandler()
    handler.setFormatter(logging.Formatter("%(asctime)s front %(levelname)s %(message)s"))
    log.addHandler(handler)
    log.setLevel(logging.INFO)
    log.propagate = False
    tls = ["--ssl-keyfile", args.ssl_keyfile, "--ssl-certfile", args.ssl_certfile]
    tls = tls if args.ssl_certfile else []
    command = [sys.executable, "-m", "flows.field_worker", "--settings", args.settings, *tls]
    scheme = "https" if args.ssl_certfile else "http"
    workers = WorkerProcesses(args.workers, command, args.host, scheme, state_dir / "logs")
    token = os.environ.get("CLUSTERTE_TOKEN") or None
    app = create_front_app(workers, state_dir, Path(args.models_root), token)
    try:
        uvicorn.run(
            app,
            host=args.host,
            port=args.port,
            log_level="warning",
            ssl_keyfile=args.ssl_keyfile,
            ssl_certfile=args.ssl_certfile,
        )
    finally:
        lock.release()
    return 0


if __name__ == "__main__":
    sys.exit(main())
