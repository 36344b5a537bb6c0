"""What every request meets before a route runs, and every answer carries after it.

``BoundedRoute``: a route's JSON body is read with a size limit (413) and a minimum rate (408),
its media type is checked (415), and it is parsed strictly: NaN, Infinity and numbers beyond a
float (``1e999``) are refused (422) instead of reaching the models as non-finite floats.
``SecurityHeaders``: the headers of every answer (API, dashboard, docs), and HEAD answered as
the GET it mirrors, without the body.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Coroutine, Iterator
from email.message import Message as EmailMessage
from typing import Any

from fastapi import Request, Response
from fastapi.dependencies.models import Dependant
from fastapi.routing import APIRoute
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from backend.api.deps import BEARER_CHALLENGE, get_current_token
from backend.core.errors import ServiceError
from backend.core.settings import Settings
from backend.services.uploads import timed_chunks

JSON_TYPES = ("application/json",)


def media_type(request: Request) -> str:
    message = EmailMessage()
    message["content-type"] = request.headers.get("content-type", "")
    return message.get_content_type() if request.headers.get("content-type") else ""


def _finite_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise ValueError(f"the number {text[:40]} is too large for a float")
    return value


def _no_constant(name: str) -> float:
    raise ValueError(f"{name} is not a JSON number (NaN and Infinity are refused)")


def strict_json(body: bytes) -> Any:
    """The JSON document in ``body``; 422 for non-finite numbers or invalid JSON."""
    try:
        return json.loads(body, parse_float=_finite_float, parse_constant=_no_constant)
    except RecursionError as exc:
        raise ServiceError(
            422, "the JSON body is nested too deeply", problem="invalid-json"
        ) from exc
    except ValueError as exc:  # JSONDecodeError, bad numbers, too many digits
        raise ServiceError(
            422, f"the body is not valid JSON: {str(exc)[:200]}", problem="invalid-json"
        ) from exc


async def read_json_body(request: Request, settings: Settings) -> None:
    """Read, bound and parse a JSON body; FastAPI then finds it parsed on the request."""
    limit = settings.max_json_bytes
    declared = request.headers.get("content-length", "")
    if declared.isdigit() and int(declared) > limit:
        raise ServiceError(413, _json_too_large(limit), problem="too-large")
    body = bytearray()
    async for chunk in timed_chunks(request, settings):
        body += chunk
        if len(body) > limit:
            raise ServiceError(413, _json_too_large(limit), problem="too-large")
    request._body = bytes(body)
    if not body:
        return
    kind = media_type(request)
    if kind and kind not in JSON_TYPES and not kind.endswith("+json"):
        raise ServiceError(
            415,
            f"unsupported media type {kind[:100]!r}: send application/json",
            problem="unsupported-media-type",
        )
    request._json = strict_json(bytes(body))


def _json_too_large(limit: int) -> str:
    return f"the JSON body is too large: the limit is {limit} bytes"


def _walk(dependant: Dependant) -> Iterator[Dependant]:
    yield dependant
    for sub in dependant.dependencies:
        yield from _walk(sub)


class BoundedRoute(APIRoute):
    """An API route whose body is bounded, typed and strictly parsed before FastAPI sees it."""

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        inner = super().get_route_handler()
        takes_json = self.body_field is not None
        needs_token = any(d.call is get_current_token for d in _walk(self.dependant))

        async def handler(request: Request) -> Response:
            # Multipart uploads are bounded and typed by their own reader, after the token
            # is checked (backend.services.uploads).
            if takes_json:
                if needs_token:
                    # Who asks comes before what they send: a caller without a token learns
                    # 401, not what is wrong with the body.
                    scheme, _, secret = request.headers.get("authorization", "").partition(" ")
                    if scheme.lower() != "bearer" or not secret.strip():
                        raise ServiceError(
                            401,
                            "missing bearer token",
                            problem="missing-token",
                            headers=BEARER_CHALLENGE,
                        )
                await read_json_body(request, request.app.state.ctx.settings)
            return await inner(request)

        return handler


API_CSP = b"default-src 'none'; frame-ancestors 'none'; base-uri 'none'; form-action 'none'"
PAGE_CSP = (
    b"default-src 'self'; img-src 'self' data: blob:; frame-src http: https:; "
    b"object-src 'none'; base-uri 'none'; form-action 'self'; frame-ancestors 'none'"
)
DOCS_CSP = (
    b"default-src 'self'; script-src 'self' 'unsafe-inline'; style-src 'self' 'unsafe-inline'; "
    b"img-src 'self' data:; worker-src 'self' blob:; object-src 'none'; base-uri 'none'; "
    b"frame-ancestors 'none'"
)
"""The docs pages load Swagger UI and ReDoc from this server only (their pages start them with
an inline script; ReDoc runs a worker from a blob); framing and plugins are refused."""
COMMON_HEADERS = [
    (b"x-content-type-options", b"nosniff"),
    (b"x-frame-options", b"DENY"),
    (b"referrer-policy", b"no-referrer"),
    (b"cross-origin-opener-policy", b"same-origin"),
    (b"cross-origin-resource-policy", b"same-origin"),
    (b"permissions-policy", b"camera=(), microphone=(), geolocation=(), payment=()"),
]


def _csp_for(path: str) -> bytes:
    if path.startswith("/dashboard"):
        return PAGE_CSP
    if path in ("/docs", "/redoc", "/docs/oauth2-redirect") or path.startswith("/docs/"):
        return DOCS_CSP
    return API_CSP


class SecurityHeaders:
    """ASGI middleware: security headers on every HTTP answer; HEAD served as GET minus body."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        head = scope["method"] == "HEAD"
        if head:
            scope = {**scope, "method": "GET"}
        path = scope.get("path", "")
        extra = [(b"content-security-policy", _csp_for(path)), *COMMON_HEADERS]
        if path.startswith("/api/"):
            extra.append((b"cache-control", b"no-store"))

        async def send_with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                present = {name.lower() for name, _ in message.get("headers", [])}
                added = [(n, v) for n, v in extra if n not in present]
                message = {**message, "headers": [*message.get("headers", []), *added]}
            elif head and message["type"] == "http.response.body":
                message = {**message, "body": b""}
            await send(message)

        await self.app(scope, receive, send_with_headers)


def multipart_file_body(**fields: dict[str, Any]) -> dict[str, Any]:
    """The OpenAPI ``requestBody`` of a route that streams a multipart upload itself (FastAPI
    cannot see form fields it does not parse): a required binary ``file`` and ``fields``."""
    properties = {"file": {"type": "string", "format": "binary"}, **fields}
    schema = {"type": "object", "required": ["file"], "properties": properties}
    return {
        "requestBody": {"required": True, "content": {"multipart/form-data": {"schema": schema}}}
    }
