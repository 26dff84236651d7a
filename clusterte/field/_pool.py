"""Where the field service plans: in its own process, or on the workers of a Dask cluster.

The HTTP front (:func:`~clusterte.field.create_app`) talks to a *pool* of
:class:`~clusterte.field.FieldSessions` and stays thin:

* :class:`LocalPool` -- one ``FieldSessions`` in the service's process (``clusterte serve``
  without ``--workers``): acts and observes run on the event loop.
* :class:`DaskPool` -- one ``FieldSessions`` actor per worker of an existing
  ``dask.distributed`` scheduler (``--address``, e.g. workers on other machines).
  Each session is owned by one worker (affinity: its requests go there, where it is in memory)
  and planning runs on as many cores as there are workers. The journals and the archive on the
  shared state directory stay the single source of truth: when a worker dies, its sessions are
  handed to the others, which rebuild them from their journals on their next request (the
  request that found the worker gone is retried there; every request is idempotent).
"""

from __future__ import annotations

import asyncio
import logging
from collections import Counter
from typing import Any

from starlette.concurrency import run_in_threadpool

from clusterte.field._common import FieldError, model_listing
from clusterte.field._sessions import FieldSessions, FieldSettings, SessionBusy

__all__ = ["DaskPool", "LocalPool"]

log = logging.getLogger("clusterte.field")


class LocalPool:
    """Sessions planned in the service's own process.

    Act and observe run on the event loop: planning is Python holding the GIL, so a worker
    thread would add two thread switches to every act (up to several ms at p95 on a busy
    machine) and no parallelism. A session busy in a worker thread (its close) is waited for
    there, not on the loop.

    Parameters
    ----------
    sessions : FieldSessions
    """

    workers = 0

    def __init__(self, sessions: FieldSessions, expire: bool = True) -> None:
        self.sessions = sessions
        self.settings = sessions.settings
        self.expire = expire  # one of several processes on a state dir expires, all evict

    async def start(self) -> None:
        return None

    async def stop(self) -> None:
        return None

    async def info(self) -> dict[str, Any]:
        return self.sessions.info()

    async def models(self) -> dict[str, Any]:
        return await run_in_threadpool(self.sessions.models)

    async def open(self, **request) -> dict[str, Any]:
        return await run_in_threadpool(self.sessions.open, **request)

    async def _on_loop(self, call, *args, **kwargs):
        try:
            return call(*args, **kwargs, wait=False)
        except SessionBusy:
            return await run_in_threadpool(call, *args, **kwargs)

    async def act(self, session_id: str, pose, target, target_index=None) -> dict[str, Any]:
        return await self._on_loop(self.sessions.act, session_id, pose, target, target_index)

    async def observe(self, session_id: str, **observation) -> dict[str, Any]:
        return await self._on_loop(self.sessions.observe, session_id, **observation)

    async def describe(self, session_id: str) -> dict[str, Any]:
        return await run_in_threadpool(self.sessions.describe, session_id)

    async def close(self, session_id: str) -> dict[str, Any]:
        return await run_in_threadpool(self.sessions.close, session_id)

    async def sweep(self) -> dict[str, Any]:
        return await run_in_threadpool(self.sessions.sweep, self.expire)

    async def stats(self) -> list[dict[str, Any]]:
        return [self.sessions.stats()]


def _worker_lost(err: BaseException) -> bool:
    """Whether ``err`` says the actor's worker is gone (not that the request failed)."""
    if isinstance(err, FieldError):
        return False
    return isinstance(err, OSError) or (
        isinstance(err, RuntimeError) and "Actor was lost" in str(err)
    )


class DaskPool:
    """Sessions planned by one :class:`FieldSessions` actor per Dask worker.

    Parameters
    ----------
    settings : FieldSettings
        What every worker serves; its paths must be the same on every worker's machine (a
        shared file system).
    address : str
        The scheduler (its workers must import ``clusterte``).
    heal_timeout : float, default=120
        Seconds a request waits for a worker to serve it after its own died.
    """

    def __init__(self, settings: FieldSettings, address: str, heal_timeout: float = 120.0) -> None:
        self.settings, self.address, self.heal_timeout = settings, address, heal_timeout
        self.client = None
        self._actors: dict[str, Any] = {}  # worker address -> FieldSessions actor
        self._owner: dict[str, str] = {}  # session id -> worker address
        self._opening: Counter = Counter()  # opens under way, per worker
        self._heal_lock: asyncio.Lock | None = None
        self._info: dict[str, Any] | None = None

    @property
    def workers(self) -> int:
        return len(self._actors)

    async def start(self) -> None:
        from distributed import Client

        self._heal_lock = asyncio.Lock()
        self.client = await Client(self.address, asynchronous=True)
        await self.client.wait_for_workers(1)
        await self._spawn_actors()
        self._info = await next(iter(self._actors.values())).info()

    async def stop(self) -> None:
        self._actors.clear()
        if self.client is not None:
            await self.client.close()

    async def _worker_addresses(self) -> list[str]:
        identity = await self.client.scheduler.identity()
        return sorted(identity["workers"])

    async def _spawn_actors(self) -> None:
        """One actor on every worker that has none (new or restarted workers)."""
        addresses = await self._worker_addresses()
        for gone in set(self._actors) - set(addresses):
            self._actors.pop(gone)
        for address in addresses:
            if address not in self._actors:
                future = self.client.submit(
                    FieldSessions,
                    self.settings,
                    actor=True,
                    workers=[address],
                    allow_other_workers=False,
                    pure=False,
                )
                self._actors[address] = await future
                log.info("field sessions on worker %s", address)

    async def _heal(self, lost: str) -> None:
        """Forget the actor of ``lost`` and wait until some worker serves again."""
        async with self._heal_lock:
            if lost in self._actors:
                self._actors.pop(lost)
                log.warning("worker %s lost: its sessions continue on the others", lost)
            loop = asyncio.get_running_loop()
            deadline = loop.time() + self.heal_timeout
            while True:
                try:
                    await self._spawn_actors()
                except Exception as err:  # a worker died while its actor was being made
                    log.warning("spawning field sessions failed (%s); retrying", err)
                if self._actors:
                    return
                if loop.time() > deadline:
                    raise FieldError(503, "no worker serves field sessions; retry later")
                await asyncio.sleep(0.5)

    def _load(self) -> Counter:
        """Open sessions per worker, counting opens still on their way."""
        load = Counter({address: 0 for address in self._actors})
        load.update(a for a in self._owner.values() if a in self._actors)
        load.update({a: n for a, n in self._opening.items() if a in self._actors})
        return load

    def _least_loaded(self) -> str:
        return min(self._load().items(), key=lambda kv: (kv[1], kv[0]))[0]

    def _route(self, session_id: str) -> str:
        address = self._owner.get(session_id)
        if address not in self._actors:
            address = self._least_loaded()
            self._owner[session_id] = address
        return address

    async def _call(self, session_id: str | None, op: str, /, *args, **kwargs):
        """Method ``op`` of the actor owning ``session_id``, retried on another worker when its
        worker is lost. ``session_id`` None: an open, on the least loaded worker."""
        for _ in range(8):
            if not self._actors:
                await self._heal("")
            address = self._least_loaded() if session_id is None else self._route(session_id)
            actor = self._actors.get(address)
            if actor is None:
                continue
            if session_id is None:
                self._opening[address] += 1
            try:
                return address, await getattr(actor, op)(*args, **kwargs)
            except Exception as err:
                if not _worker_lost(err):
                    raise
                await self._heal(address)
            finally:
                if session_id is None:
                    self._opening[address] -= 1
        raise FieldError(503, "the workers keep failing; retry later")

    async def info(self) -> dict[str, Any]:
        return dict(self._info)

    async def models(self) -> dict[str, Any]:
        return await run_in_threadpool(model_listing, self.settings.models_root)

    async def open(self, **request) -> dict[str, Any]:
        address, record = await self._call(None, "open", **request)
        self._owner[record["session_id"]] = address
        return record

    async def act(self, session_id: str, pose, target, target_index=None) -> dict[str, Any]:
        return (await self._call(session_id, "act", session_id, pose, target, target_index))[1]

    async def observe(self, session_id: str, **observation) -> dict[str, Any]:
        return (await self._call(session_id, "observe", session_id, **observation))[1]

    async def describe(self, session_id: str) -> dict[str, Any]:
        return (await self._call(session_id, "describe", session_id))[1]

    async def close(self, session_id: str) -> dict[str, Any]:
        report = (await self._call(session_id, "close", session_id))[1]
        self._owner.pop(session_id, None)
        return report

    async def sweep(self) -> dict[str, Any]:
        """Every worker evicts its idle sessions; one expires the abandoned ones."""
        try:
            await self._spawn_actors()  # workers that joined since
        except Exception as err:
            log.warning("could not look for new workers: %s", err)
        results = []
        for i, (address, actor) in enumerate(list(self._actors.items())):
            try:
                results.append(await actor.sweep(expire=i == 0))
            except Exception as err:
                if not _worker_lost(err):
                    raise
                await self._heal(address)
        expired = [sid for r in results for sid in r["expired"]]
        for sid in expired:
            self._owner.pop(sid, None)
        return {"evicted": sum(r["evicted"] for r in results), "expired": expired}

    async def stats(self) -> list[dict[str, Any]]:
        out = []
        for address, actor in list(self._actors.items()):
            try:
                out.append({"worker": address, **(await actor.stats())})
            except Exception as err:
                if not _worker_lost(err):
                    raise
        return out
