"""The HTTP service for field robots (FastAPI; OpenAPI at ``/docs``)."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import AsyncIterator, Callable
from typing import Annotated, Literal

from fastapi import Depends, FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from pydantic import BaseModel, ConfigDict, Field

from clusterte.field._common import cut, open_session_ids
from clusterte.field._http import answer_field_errors, bearer_auth
from clusterte.field._metrics import CONTENT_TYPE, FieldMetrics, Measure
from clusterte.field._pool import DaskPool, LocalPool
from clusterte.field._sessions import FieldSessions, FieldSettings
from clusterte.methods import HEADLINE

__all__ = ["create_app"]


log = logging.getLogger("clusterte.field")

Pose = Annotated[list[float], Field(min_length=3, max_length=3, description="(x, y, yaw)")]
Point = Annotated[list[float], Field(min_length=2, max_length=2, description="(x, y)")]
Outcome = Annotated[
    list[float], Field(min_length=3, max_length=3, description="(dx, dy, dyaw), robot frame")
]


class _Body(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class OpenRequest(_Body):
    robot_id: str = Field(description="the robot's name, e.g. 'hexapod-07'")
    method: str = Field(HEADLINE, description="one of GET /models 'methods'")
    repertoire_id: str = Field(description="content hash of the repertoire the robot runs")
    model: int | Literal["current"] = Field(
        "current", description="a model version, or 'current' (pinned for the session's life)"
    )
    seed: int = Field(0, ge=0, description="the planner's seed")
    replicate: int = Field(0, ge=0)


class ActRequest(_Body):
    pose: Pose
    target: Point
    target_index: int | None = Field(None, ge=0)


class ObserveRequest(_Body):
    policy_id: int = Field(ge=0)
    outcome: Outcome | None = Field(
        description="measured (dx, dy, dyaw) in the robot frame at the action's start; null: "
        "the measurement was lost (the robot did not move)"
    )
    start_pose: Pose
    time: float = Field(description="seconds since the session's start, at the action's end")
    end_pose: Pose | None = None
    collision: bool = False
    flipped: bool = False
    step: int | None = Field(None, ge=0, description="the decision's step (makes retries safe)")


async def _sweep_forever(pool: LocalPool | DaskPool, every: float) -> None:
    """Sweep ``pool`` every ``every`` seconds, forever; a failed sweep is logged and retried."""
    while True:
        await asyncio.sleep(every)
        try:
            done = await pool.sweep()
            if done["evicted"] or done["expired"]:
                log.info(
                    "sweep: %d evicted from memory, %d expired %s",
                    done["evicted"],
                    len(done["expired"]),
                    done["expired"][:5],
                )
        except Exception:
            log.exception("sweep failed (the next one retries)")


def _lifespan(
    pool: LocalPool | DaskPool, every: float
) -> Callable[[FastAPI], contextlib.AbstractAsyncContextManager[None]]:
    """The app's lifespan: ``pool`` started, and swept every ``every`` seconds, while it runs."""

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        await pool.start()
        task = asyncio.create_task(_sweep_forever(pool, every))
        try:
            yield
        finally:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
            await pool.stop()

    return lifespan


def _answer_invalid_requests(app: FastAPI) -> None:
    """A request failing validation gets a 422 with one readable message (logged)."""

    @app.exception_handler(RequestValidationError)
    def _invalid(request: Request, err: RequestValidationError) -> JSONResponse:
        # One readable message (the offending value may be NaN, which JSON cannot carry).
        # Never the value itself, and a location (an unknown field's name) cut short.
        errors = [
            {"loc": [cut(str(x)) for x in e["loc"]], "msg": cut(e["msg"]), "type": e["type"]}
            for e in err.errors()[:10]
        ]
        message = "; ".join(f"{'.'.join(e['loc'])}: {e['msg']}" for e in errors)
        log.info("%s %s -> 422 %s", request.method, request.url.path, message)
        return JSONResponse({"detail": message, "errors": errors}, status_code=422)


def _add_service_routes(
    app: FastAPI,
    pool: LocalPool | DaskPool,
    settings: FieldSettings,
    metrics: FieldMetrics,
    auth: list,
) -> None:
    """The service's own routes: /health, /metrics, /workers and /models."""

    @app.get("/health", dependencies=auth)
    async def health() -> dict:
        info, models = await pool.info(), await pool.models()
        return {
            "status": "ok",
            "repertoire_id": info["repertoire_id"],
            "n_policies": info["n_policies"],
            "current_model": models["current"],
            "open_sessions": len(open_session_ids(settings.state_dir)),
            "workers": pool.workers,
        }

    @app.get("/metrics", dependencies=auth)
    async def prometheus() -> Response:
        workers = await pool.stats()
        body = metrics.render(len(open_session_ids(settings.state_dir)), workers)
        return Response(body, media_type=CONTENT_TYPE)

    @app.get("/workers", dependencies=auth)
    async def workers() -> list[dict]:
        """Each planning process: its pid, sessions in memory and counters."""
        return await pool.stats()

    @app.get("/models", dependencies=auth)
    async def models() -> dict:
        return await pool.models()


def _add_session_routes(
    app: FastAPI,
    pool: LocalPool | DaskPool,
    metrics: FieldMetrics,
    auth: list,
    advertise_url: bool,
) -> None:
    """The routes of a robot's session: open, describe, act, observe and close."""

    @app.post("/sessions", status_code=201, dependencies=auth)
    async def open_session(
        body: OpenRequest, request: Request, session_key: str | None = None
    ) -> dict:
        record = await pool.open(**body.model_dump(), session_key=session_key)
        if advertise_url:
            record = {**record, "url": str(request.base_url).rstrip("/")}
        log.info(
            "open %s: %s on model %s", record["session_id"], body.method, record["model_version"]
        )
        return record

    @app.get("/sessions/{session_id}", dependencies=auth)
    async def get_session(session_id: str) -> dict:
        return await pool.describe(session_id)

    @app.post("/sessions/{session_id}/act", dependencies=auth)
    async def act(session_id: str, body: ActRequest) -> dict:
        t0 = time.perf_counter()
        d = await pool.act(session_id, body.pose, body.target, body.target_index)
        metrics.plan.observe(d["plan_seconds"])
        log.info(
            "act %s step %d: policy %d (plan %.1f ms, request %.1f ms)",
            session_id,
            d["step"],
            d["policy_id"],
            1e3 * d["plan_seconds"],
            1e3 * (time.perf_counter() - t0),
        )
        return d

    @app.post("/sessions/{session_id}/observe", dependencies=auth)
    async def observe(session_id: str, body: ObserveRequest) -> dict:
        row = await pool.observe(session_id, **body.model_dump())
        log.info(
            "observe %s step %d: %s", session_id, row["step"], "reached" if row["reached"] else "-"
        )
        return row

    @app.post("/sessions/{session_id}/close", dependencies=auth)
    async def close(session_id: str) -> dict:
        report = await pool.close(session_id)
        log.info("close %s: %s", session_id, report)
        return report


def create_app(
    pool: FieldSessions | LocalPool | DaskPool,
    token: str | None = None,
    sweep_every: float | None = None,
    advertise_url: bool = False,
) -> FastAPI:
    """The service around ``pool`` (a :class:`FieldSessions` plans in this process); with
    ``token``, every request needs ``Authorization: Bearer <token>`` (401 otherwise).
    ``advertise_url``: an open answers this service's own ``url`` (a worker behind a front:
    the robot talks to it directly).

    ``sweep_every`` seconds (default: a quarter of the settings' eviction time, at most 60),
    idle sessions are evicted from memory and abandoned ones expired (:meth:`FieldSessions.sweep`).
    The pool starts and stops with the app (its lifespan)."""
    if isinstance(pool, FieldSessions):
        pool = LocalPool(pool)
    settings = pool.settings
    every = sweep_every if sweep_every is not None else min(60.0, settings.evict_after / 4)
    metrics = FieldMetrics()
    app = FastAPI(
        title="clusterte field service",
        description="Robots adapt with the fleet's model and upload what they experienced.",
        version="1",
        lifespan=_lifespan(pool, every),
    )
    app.add_middleware(Measure, metrics=metrics)

    answer_field_errors(app)
    _answer_invalid_requests(app)

    auth = [Depends(bearer_auth(token))]
    _add_service_routes(app, pool, settings, metrics, auth)
    _add_session_routes(app, pool, metrics, auth, advertise_url)
    return app
