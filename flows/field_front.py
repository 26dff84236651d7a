"""The front of ``clusterte serve CONFIG --workers N``: ``clusterte serve`` computes the
settings, starts this in its place (``exec``: the pipeline's modules it imported leave memory)
and this starts the workers (:mod:`flows.field_worker`) and redirects robots to them.
Not started by hand."""

from __future__ import annotations

import argparse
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

    from clusterte.field._front import WorkerProcesses, create_front_app
    from flows.field_process import hold_state_dir, run_http, service_log, token

    state_dir = Path(args.state_dir)
    lock = hold_state_dir(state_dir)
    service_log("front")
    tls = ["--ssl-keyfile", args.ssl_keyfile, "--ssl-certfile", args.ssl_certfile]
    tls = tls if args.ssl_certfile else []
    command = [sys.executable, "-m", "flows.field_worker", "--settings", args.settings, *tls]
    scheme = "https" if args.ssl_certfile else "http"
    secret = token()
    workers = WorkerProcesses(
        args.workers, command, args.host, scheme, state_dir / "logs", token=secret
    )
    app = create_front_app(workers, Path(args.models_root), secret)
    try:
        run_http(app, args.host, args.port, args.ssl_keyfile, args.ssl_certfile)
    finally:
        lock.release()
    return 0


if __name__ == "__main__":
    sys.exit(main())
