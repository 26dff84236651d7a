"""The HTTP service for field robots (FastAPI; OpenAPI at ``/docs``)."""

from __future__ import annotations

import hmac
import logging
import time
from typing import Annotated, Literal

from fastapi import Depends, FastAPI, Header, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel, ConfigDict, Field
from starlette.concurrency import run_in_threadpool

from clusterte.field._sessions import FieldError, FieldSessions, SessionBusy, cut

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
    method: str = Field("proposed", description="one of GET /models 'methods'")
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


def create_app(sessions: FieldSessions, token: str | None = None) -> FastAPI:
    """The service around ``sessions``; with ``token``, every request needs ``Authorization:
    Bearer <token>`` (401 otherwise)."""
    app = FastAPI(
        title="clusterte field service",
        description="Robots adapt with the fleet's model and upload what they experienced.",
        version="1",
    )

    # async: a sync dependency would cost every request a hop to the thread pool.
    async def authorize(authorization: Annotated[str | None, Header()] = None) -> None:
        if token is None:
            return
        given = (authorization or "").removeprefix("Bearer ").strip()
        if not authorization or not hmac.compare_digest(given.encode(), token.encode()):
            raise FieldError(401, "missing or wrong bearer token (Authorization: Bearer ...)")

    @app.exception_handler(FieldError)
    def _field_error(request: Request, err: FieldError) -> JSONResponse:
        log.info("%s %s -> %d %s", request.method, request.url.path, err.status, err.message)
        headers = {"WWW-Authenticate": "Bearer"} if err.status == 401 else None
        return JSONResponse({"detail": err.message}, status_code=err.status, headers=headers)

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

    auth = [Depends(authorize)]

    @app.get("/health", dependencies=auth)
    def health() -> dict:
        models = sessions.models()
        return {
            "status": "ok",
            "repertoire_id": sessions.settings.repertoire_id,
            "n_policies": sessions.context.K,
            "current_model": models["current"],
            "open_sessions": len(sessions.open_sessions()),
        }

    @app.get("/models", dependencies=auth)
    def models() -> dict:
        return sessions.models()

    @app.post("/sessions", status_code=201, dependencies=auth)
    def open_session(body: OpenRequest) -> dict:
        record = sessions.open(**body.model_dump())
        log.info(
            "open %s: %s on model %s", record["session_id"], body.method, record["model_version"]
        )
        return record

    @app.get("/sessions/{session_id}", dependencies=auth)
    def get_session(session_id: str) -> dict:
        return sessions.describe(session_id)

    async def on_loop(call, *args, **kwargs):
        """Act and observe run on the event loop: planning is Python holding the GIL, so a
        worker thread would add two thread switches to every act (up to several ms at p95 on
        a busy machine) and no parallelism. A session busy in a worker thread (its close)
        is waited for there, not on the loop."""
        try:
            return call(*args, **kwargs, wait=False)
        except SessionBusy:
            return await run_in_threadpool(call, *args, **kwargs)

    @app.post("/sessions/{session_id}/act", dependencies=auth)
    async def act(session_id: str, body: ActRequest) -> dict:
        t0 = time.perf_counter()
        d = await on_loop(sessions.act, session_id, body.pose, body.target, body.target_index)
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
        row = await on_loop(sessions.observe, session_id, **body.model_dump())
        log.info(
            "observe %s step %d: %s", session_id, row["step"], "reached" if row["reached"] else "-"
        )
        return row

    @app.post("/sessions/{session_id}/close", dependencies=auth)
    def close(session_id: str) -> dict:
        report = sessions.close(session_id)
        log.info("close %s: %s", session_id, report)
        return report

    return app
