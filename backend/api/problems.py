"""Error answers as ``application/problem+json`` (RFC 9457), one stable ``type`` per problem.

Every error the API gives has ``type`` (``urn:tubewatch:problem:<name>``), ``title``, ``status``,
``detail`` (a sentence naming the problem) and ``instance`` (the path asked for); a refused body
adds ``errors``: where each problem is and what it is, never the value sent (a 50 MB string or a
NaN must not come back). ``PROBLEM_RESPONSES`` documents the same in the OpenAPI schema.
"""

from __future__ import annotations

import logging
from http import HTTPStatus
from typing import Any

import sqlalchemy as sa
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel, Field
from starlette.exceptions import HTTPException as StarletteHTTPException

from backend.core.errors import DEFAULT_PROBLEMS, PROBLEM_BASE, ServiceError
from backend.core.storage import StorageUnavailableError, StoredFileMissingError

log = logging.getLogger(__name__)

MEDIA_TYPE = "application/problem+json"
MAX_ERRORS = 20
MAX_MESSAGE_CHARS = 300


class ProblemError(BaseModel):
    loc: list[str | int] = Field(description="Where: body, query, path or header, then the field")
    msg: str
    type: str


class Problem(BaseModel):
    """An error answer (RFC 9457)."""

    type: str = Field(description="urn:tubewatch:problem:<name>, stable per kind of error")
    title: str
    status: int
    detail: str
    instance: str
    errors: list[ProblemError] | None = None


PROBLEM_RESPONSES: dict[int | str, dict[str, Any]] = {
    status: {
        "description": HTTPStatus(status).phrase,
        "model": Problem,
        "content": {MEDIA_TYPE: {}},
    }
    for status in (400, 401, 403, 404, 408, 409, 413, 415, 422, 429, 503, 507)
}
"""Every API route can answer these; each is a :class:`Problem`."""


def problem_response(
    request: Request,
    status: int,
    detail: str,
    problem: str | None = None,
    *,
    errors: list[dict[str, Any]] | None = None,
    headers: dict[str, str] | None = None,
) -> JSONResponse:
    body: dict[str, Any] = {
        "type": PROBLEM_BASE + (problem or DEFAULT_PROBLEMS.get(status, "error")),
        "title": HTTPStatus(status).phrase if status in HTTPStatus._value2member_map_ else "Error",
        "status": status,
        "detail": detail,
        "instance": request.url.path[:500],
    }
    if errors is not None:
        body["errors"] = errors
    return JSONResponse(body, status_code=status, headers=headers, media_type=MEDIA_TYPE)


def _short(text: str) -> str:
    return text if len(text) <= MAX_MESSAGE_CHARS else text[: MAX_MESSAGE_CHARS - 3] + "..."


def validation_errors(raw: list[Any]) -> list[dict[str, Any]]:
    """Pydantic's errors without their input (and without ctx, which may hold it)."""
    out = []
    for error in raw[:MAX_ERRORS]:
        loc = [p if isinstance(p, int) else _short(str(p)) for p in error.get("loc", ())]
        out.append({"loc": loc, "msg": _short(str(error.get("msg", ""))), "type": error["type"]})
    return out


def install_problem_handlers(app: FastAPI) -> None:
    """Every error of ``app`` as a problem answer."""

    @app.exception_handler(ServiceError)
    async def _service_error(request: Request, exc: ServiceError) -> JSONResponse:
        return problem_response(
            request, exc.status_code, exc.detail, exc.problem, headers=exc.headers
        )

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        return problem_response(
            request, exc.status_code, str(exc.detail), headers=dict(exc.headers or {})
        )

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = validation_errors(list(exc.errors()))
        where = "; ".join(f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in errors[:3])
        more = f" (and {len(exc.errors()) - 3} more)" if len(exc.errors()) > 3 else ""
        return problem_response(
            request, 422, _short(f"invalid request: {where}") + more, "validation", errors=errors
        )

    @app.exception_handler(StorageUnavailableError)
    async def _store_down(request: Request, exc: StorageUnavailableError) -> JSONResponse:
        log.warning("store unavailable for %s %s: %s", request.method, request.url.path, exc)
        return problem_response(
            request,
            503,
            # What is wrong (bucket, endpoint, credentials) is for the log and an admin's
            # readiness details, not for every client.
            "the file store is unavailable for now; try again (the server's log and an "
            "admin's GET /api/v1/health/ready name the problem)",
            "storage-unavailable",
            headers={"Retry-After": "5"},
        )

    @app.exception_handler(StoredFileMissingError)
    async def _file_gone(request: Request, exc: StoredFileMissingError) -> JSONResponse:
        return problem_response(
            request, 404, "a stored file is missing from the store", "not-found"
        )

    @app.exception_handler(sa.exc.OperationalError)
    @app.exception_handler(sa.exc.InterfaceError)
    @app.exception_handler(sa.exc.TimeoutError)
    async def _database_down(request: Request, exc: Exception) -> JSONResponse:
        log.warning("database unavailable for %s %s: %s", request.method, request.url.path, exc)
        return problem_response(
            request,
            503,
            "the database is unavailable for now; try again",
            "database-unavailable",
            headers={"Retry-After": "2"},
        )
