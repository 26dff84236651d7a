"""N planning processes behind one address: the front of ``clusterte serve --workers N``.

Each worker is a whole single-process service (:func:`~clusterte.field.create_app` on a
:class:`~clusterte.field.LocalPool`) on its own port, all on the same state directory. The
front plans nothing; it answers ``/health``, ``/models``, ``/metrics`` and ``/workers``, and
sends every session request to the session's owner with a ``307`` redirect (method and body
kept). The session id names its owner: ``<robot_id>-s<key>``, owner ``crc32(key) % N``; a new
session's key is drawn so that it lands on the next worker in turn. An open answers the
worker's ``url``, and :class:`~clusterte.field.RemoteSession` talks to it directly from then
on (no hop through the front), coming back to the front when it cannot reach it.

A worker that dies is restarted by the front on its port; meanwhile its sessions go to the
next live worker, which rebuilds them from their journals (each request holds its session's
file lock and catches up with the journal first, so a session that moves between processes
never diverges). The journals and the archive stay the single source of truth.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import secrets
import socket
import subprocess
import time
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
from fastapi import Depends, FastAPI, Request
from fastapi.responses import RedirectResponse, Response

from clusterte.field._common import SESSION_KEY, FieldError, model_listing, quote
from clusterte.field._http import answer_field_errors, bearer_auth
from clusterte.field._metrics import CONTENT_TYPE, FieldMetrics, Measure, relabel

__all__ = ["WorkerProcesses", "create_front_app", "owner_of", "session_key"]

log = logging.getLogger("clusterte.field")


def owner_of(key: str, n: int) -> int:
    """The worker slot that owns a session key (its id's last 12 hex digits)."""
    return zlib.crc32(key.encode()) % n


def session_key(slot: int, n: int) -> str:
    """A fresh session key owned by ``slot`` of ``n``."""
    while True:
        key = secrets.token_hex(6)
        if owner_of(key, n) == slot:
            return key


def _free_port(host: str) -> int:
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


@dataclass
class _Slot:
    index: int
    port: int
    url: str
    proc: subprocess.Popen | None = None
    ready: bool = False
    restarts: int = 0
    log_path: Path | None = None

    @property
    def alive(self) -> bool:
        return self.ready and self.proc is not None and self.proc.poll() is None


class WorkerProcesses:
    """Start, watch and restart ``n`` worker services of one config.

    Parameters
    ----------
    n : int
    command : list of str
        The worker's command line (:mod:`flows.field_worker` and its settings); each gets
        ``--host``, ``--port`` and ``--slot`` added.
    host : str
    scheme : {"http", "https"}
    log_dir : Path
        One log file per worker (``worker-<k>.log``).
    token : str, optional
        The service's bearer token (the front's own requests to its workers send it).
    """

    def __init__(
        self,
        n: int,
        command: list[str],
        host: str,
        scheme: str,
        log_dir: Path,
        token: str | None = None,
    ) -> None:
        if n < 1:
            raise ValueError(f"need at least one worker, got {n}")
        self.command, self.host, self.log_dir = list(command), host, Path(log_dir)
        self.auth_headers = {"Authorization": f"Bearer {token}"} if token else {}
        connect = "127.0.0.1" if host in ("0.0.0.0", "::") else host
        self.slots = []
        for k in range(n):
            port = _free_port(host)
            self.slots.append(_Slot(k, port, f"{scheme}://{connect}:{port}"))
        # The front asks its own workers on this machine (health, counters): their certificate
        # names the address robots use, not the loopback.
        self.http = httpx.AsyncClient(timeout=10, verify=False)
        self._watch: asyncio.Task | None = None

    @property
    def n(self) -> int:
        return len(self.slots)

    def _spawn(self, slot: _Slot) -> None:
        cmd = [*self.command, "--host", self.host, "--port", str(slot.port)]
        cmd += ["--slot", str(slot.index)]
        slot.log_path = self.log_dir / f"worker-{slot.index}.log"
        # Sessions come and go by the thousand: glibc's per-thread arenas and untrimmed heaps
        # kept a worker's freed sessions resident (as Dask does for its workers).
        env = {"MALLOC_ARENA_MAX": "2", "MALLOC_TRIM_THRESHOLD_": "65536", **os.environ}
        with open(slot.log_path, "a") as out:
            slot.proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=env)
        slot.ready = False

    async def _wait_ready(self, slot: _Slot, timeout: float = 300.0) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if slot.proc.poll() is not None:
                return  # died while starting: the watcher restarts it
            with contextlib.suppress(httpx.HTTPError):
                r = await self.http.get(f"{slot.url}/health", headers=self.auth_headers)
                if r.status_code == 200:
                    slot.ready = True
                    log.info("worker %d ready on %s (pid %d)", slot.index, slot.url, slot.proc.pid)
                    return
            await asyncio.sleep(0.25)
        raise RuntimeError(f"worker {slot.index} did not start: see {slot.log_path}")

    async def start(self) -> None:
        self.log_dir.mkdir(parents=True, exist_ok=True)
        for slot in self.slots:
            self._spawn(slot)
        await asyncio.gather(*(self._wait_ready(s) for s in self.slots))
        self._watch = asyncio.create_task(self._watcher())

    async def _watcher(self) -> None:
        while True:
            await asyncio.sleep(0.5)
            for slot in self.slots:
                if slot.proc is not None and slot.proc.poll() is not None:
                    log.warning(
                        "worker %d (pid %d) exited with %s: its sessions go to the next worker "
                        "while it restarts",
                        slot.index,
                        slot.proc.pid,
                        slot.proc.returncode,
                    )
                    slot.ready = False
                    slot.restarts += 1
                    self._spawn(slot)
                    asyncio.create_task(self._wait_ready(slot))

    async def stop(self) -> None:
        if self._watch is not None:
            self._watch.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._watch
        for slot in self.slots:
            if slot.proc is not None and slot.proc.poll() is None:
                slot.proc.terminate()
        for slot in self.slots:
            if slot.proc is not None:
                try:
                    slot.proc.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    slot.proc.kill()
        await self.http.aclose()

    def route(self, key: str) -> _Slot:
        """The live slot serving a session key: its owner, or the next live one."""
        first = owner_of(key, self.n)
        for step in range(self.n):
            slot = self.slots[(first + step) % self.n]
            if slot.alive:
                return slot
        raise FieldError(503, "no worker is up (restarting); retry")

    async def stats(self) -> list[dict[str, Any]]:
        async def one(slot: _Slot) -> list[dict[str, Any]]:
            if not slot.alive:
                return []
            try:
                r = await self.http.get(f"{slot.url}/workers", headers=self.auth_headers)
                r.raise_for_status()
            except httpx.HTTPError:
                return []
            rows = r.json()
            for row in rows:
                row |= {"slot": slot.index, "url": slot.url, "restarts": slot.restarts}
            return rows

        return [row for rows in await asyncio.gather(*(one(s) for s in self.slots)) for row in rows]


def create_front_app(
    workers: WorkerProcesses, models_root: Path, token: str | None = None
) -> FastAPI:
    """The front: health, models, metrics and workers; every session request redirected (307)
    to its owner."""
    metrics = FieldMetrics("clusterte_field_front", sessions=False)
    turn = {"next": 0}

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI):
        await workers.start()
        try:
            yield
        finally:
            await workers.stop()

    app = FastAPI(
        title="clusterte field service (front)",
        description="Sends each robot's session to the worker that plans it.",
        version="1",
        lifespan=lifespan,
    )
    app.add_middleware(Measure, metrics=metrics)

    answer_field_errors(app)
    auth = [Depends(bearer_auth(token))]

    @app.get("/health", dependencies=auth)
    async def health() -> dict:
        live = [s for s in workers.slots if s.alive]
        if not live:
            raise FieldError(503, "no worker is up (starting or restarting); retry")
        r = await workers.http.get(f"{live[0].url}/health", headers=workers.auth_headers)
        answer = r.json()
        answer["workers"] = len(live)
        return answer

    @app.get("/models", dependencies=auth)
    async def models() -> dict:
        return await asyncio.to_thread(model_listing, models_root)

    @app.get("/workers", dependencies=auth)
    async def worker_stats() -> list[dict]:
        return await workers.stats()

    @app.get("/metrics", dependencies=auth)
    async def prometheus() -> Response:
        """Every worker's metrics (label ``worker``) and the front's own
        (``clusterte_field_front_*``: its redirects)."""

        async def one(slot) -> str:
            if not slot.alive:
                return ""
            with contextlib.suppress(httpx.HTTPError):
                r = await workers.http.get(f"{slot.url}/metrics", headers=workers.auth_headers)
                if r.status_code == 200:
                    return r.text
            return ""

        texts = await asyncio.gather(*(one(s) for s in workers.slots))
        lines = []
        for k, text in enumerate(texts):
            lines += relabel(text, "worker", str(k), with_help=not lines)
        own = metrics.render().decode()
        return Response("\n".join(lines) + "\n" + own, media_type=CONTENT_TYPE)

    @app.post("/sessions", dependencies=auth)
    async def open_session(request: Request) -> Response:
        n = workers.n
        for _ in range(n):
            slot = workers.slots[turn["next"] % n]
            turn["next"] += 1
            if slot.alive:
                key = session_key(slot.index, n)
                there = request.url.replace(port=slot.port, query=f"session_key={key}")
                return RedirectResponse(str(there), 307)
        raise FieldError(503, "no worker is up (restarting); retry")

    @app.api_route("/sessions/{session_id}{rest:path}", methods=["GET", "POST"], dependencies=auth)
    async def to_owner(session_id: str, rest: str, request: Request) -> Response:
        key = session_id.rpartition("-s")[2]
        if not SESSION_KEY.fullmatch(key):
            raise FieldError(404, f"unknown session {quote(session_id)}")
        slot = workers.route(key)
        return RedirectResponse(str(request.url.replace(port=slot.port)), 307)

    return app
