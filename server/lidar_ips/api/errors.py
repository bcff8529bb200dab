"""Errors to HTTP: every refusal is a typed JSON body with a documented status, never a
traceback.

Body: ``{"error": {"status": 404, "type": "not_found", "message": "no node 'cart-9'"}}``
(plus ``"detail"``, a list of field problems, for request validation).

| exception | status | type |
|---|---|---|
| credentials missing or wrong (``AuthError``) | 401 | ``unauthorized`` |
| the key's role is too low (``ForbiddenError``) | 403 | ``forbidden`` |
| ``NotFoundError`` | 404 | ``not_found`` |
| ``ConflictError`` | 409 | ``conflict`` |
| body over the limit | 413 | ``too_large`` |
| a request that does not match its schema; a document we reject | 422 | ``invalid`` |
| ``SchemaError`` / database unreachable | 503 | ``unavailable`` |
| anything else (a bug: logged with its traceback on the server) | 500 | ``internal`` |
"""

from __future__ import annotations

import logging
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from lidar_ips.credentials import AuthError
from lidar_ips.errors import (
    ConflictError,
    LidarIpsError,
    NotFoundError,
    SchemaError,
    StorageError,
)

log = logging.getLogger(__name__)


class ForbiddenError(AuthError):
    """Valid credentials whose role does not allow the request (HTTP 403)."""


class TooLargeError(LidarIpsError):
    """A request body over ``limits.max_body_bytes`` (HTTP 413)."""


_HTTP_TYPES = {400: "bad_request", 401: "unauthorized", 403: "forbidden", 404: "not_found",
               405: "method_not_allowed", 409: "conflict", 413: "too_large", 422: "invalid",
               429: "rate_limited", 503: "unavailable"}  # fmt: skip


def error_body(status: int, kind: str, message: str, **extra: Any) -> dict[str, Any]:
    return {"error": {"status": status, "type": kind, "message": message, **extra}}


def status_of(exc: LidarIpsError) -> tuple[int, str]:
    if isinstance(exc, ForbiddenError):
        return 403, "forbidden"
    if isinstance(exc, AuthError):
        return 401, "unauthorized"
    if isinstance(exc, NotFoundError):
        return 404, "not_found"
    if isinstance(exc, ConflictError):
        return 409, "conflict"
    if isinstance(exc, TooLargeError):
        return 413, "too_large"
    if isinstance(exc, SchemaError):
        return 503, "unavailable"
    if isinstance(exc, StorageError):
        return 422, "invalid"
    return 422, "invalid"


def install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(LidarIpsError)
    async def _ours(request: Request, exc: LidarIpsError) -> JSONResponse:
        status, kind = status_of(exc)
        headers = {"WWW-Authenticate": "Bearer"} if status == 401 else None
        return JSONResponse(error_body(status, kind, str(exc)), status, headers=headers)

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        detail = [
            {"loc": [str(p) for p in e.get("loc", ())], "msg": str(e.get("msg", ""))}
            for e in exc.errors()
        ]
        return JSONResponse(
            error_body(422, "invalid", "the request does not match its schema", detail=detail),
            422,
        )

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        kind = _HTTP_TYPES.get(exc.status_code, "error")
        return JSONResponse(
            error_body(exc.status_code, kind, str(exc.detail)),
            exc.status_code,
            headers=getattr(exc, "headers", None),
        )

    @app.exception_handler(Exception)
    async def _bug(request: Request, exc: Exception) -> JSONResponse:
        log.exception("internal error on %s %s", request.method, request.url.path)
        return JSONResponse(
            error_body(500, "internal", "internal error (see the gateway log)"), 500
        )
