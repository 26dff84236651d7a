"""One planning process of ``clusterte serve CONFIG --workers N``, started by the front
(:class:`clusterte.field._front.WorkerProcesses`), not by hand.

It serves the front's settings (a pickle the front wrote) as a whole single-process service
on its own port; slot 0 also expires abandoned sessions. It imports only the field service,
not the pipeline's flows, so it stays small.
"""

from __future__ import annotations

import argparse
import os
import pickle
import sys
import threading
import time
from pathlib import Path


def _exit_with_parent() -> None:
    """End this worker when its front dies (even by SIGKILL), not run on as an orphan."""
    parent = os.getppid()

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(0)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--settings", required=True, help="the front's FieldSettings (pickle)")
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, required=True)
    ap.add_argument("--slot", type=int, required=True)
    ap.add_argument("--ssl-keyfile")
    ap.add_argument("--ssl-certfile")
    args = ap.parse_args(argv)
    _exit_with_parent()

    from clusterte.field import FieldSessions, LocalPool, create_app
    from flows.field_process import run_http, service_log, token

    settings = pickle.loads(Path(args.settings).read_bytes())
    service_log(f"worker {args.slot}")
    pool = LocalPool(FieldSessions(settings), expire=args.slot == 0)
    app = create_app(pool, token(), advertise_url=True)
    run_http(app, args.host, args.port, args.ssl_keyfile, args.ssl_certfile)
    return 0


if __name__ == "__main__":
    sys.exit(main())
