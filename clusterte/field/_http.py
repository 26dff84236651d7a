"""What every HTTP face of the field service shares (the single-process app, a worker, the
front): the bearer-token check and the answer to a :class:`FieldError`."""

from __future__ import annotations

import hmac
import logging
from typing import Annotated

from fastapi import FastAPI, Header, Request
from fastapi.responses import JSONResponse

from clusterte.field._common import FieldError

__all__ = ["bearer_auth", "answer_field_errors"]

log = logging.getLogger("clusterte.field")


def bearer_auth(token: str | None):
    """A FastAPI dependency: with ``token``, ``Authorization: Bearer <token>`` or a 401."""

    # async: a sync dependency would cost every request a hop to the thread pool.
    async def authorize(authorization: Annotated[str | None, Header()] = None) -> None:
        if token is None:
            return
        given = (authorization or "").removeprefix("Bearer ").strip()
        if not authorization or not hmac.compare_digest(given.encode(), token.encode()):
            raise FieldError(401, "missing or wrong bearer token (Authorization: Bearer ...)")

    return authorize


def answer_field_errors(app: FastAPI) -> None:
    """A :class:`FieldError` becomes its status and ``{"detail": message}`` (logged)."""

    @app.exception_handler(FieldError)
    def _field_error(request: Request, err: FieldError) -> JSONResponse:
        log.info("%s %s -> %d %s", request.method, request.url.path, err.status, err.message)
        headers = {"WWW-Authenticate": "Bearer"} if err.status == 401 else None
        return JSONResponse({"detail": err.message}, status_code=err.status, headers=headers)
