"""Every HTTP request's id and its one access log line.

The id is the caller's ``X-Request-ID`` when it is sane (``backend.core.logs.new_request_id``),
else a fresh one; it is returned in the answer's ``X-Request-ID`` and carried by every log line
written while the request runs, and by the comparison job it queues. The access line
(logger ``tubewatch.access``) names the method, the route template (as /metrics does), the
path, the status and the duration.
"""

from __future__ import annotations

import logging
import time

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from backend.core.logs import REQUEST_ID_HEADER, log_context, new_request_id
from backend.services.metrics import route_template

log = logging.getLogger("tubewatch.access")
_HEADER = REQUEST_ID_HEADER.lower().encode()


class RequestLog:
    """ASGI middleware, outermost: the request id for the whole request, then the access line."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        incoming = dict(scope.get("headers", [])).get(_HEADER, b"").decode("latin-1")
        rid = new_request_id(incoming)
        if scope["type"] == "websocket":  # a stream's lines carry the id; no access line
            with log_context(request=rid):
                await self.app(scope, receive, send)
            return
        started = time.perf_counter()
        status = 500

        async def send_with_id(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = int(message["status"])
                headers = [(n, v) for n, v in message.get("headers", []) if n.lower() != _HEADER]
                message = {**message, "headers": [*headers, (_HEADER, rid.encode())]}
            await send(message)

        with log_context(request=rid):
            try:
                await self.app(scope, receive, send_with_id)
            except Exception:
                self._access_line(scope, status, started, failed=True)
                raise
            self._access_line(scope, status, started, failed=False)

    @staticmethod
    def _access_line(scope: Scope, status: int, started: float, *, failed: bool) -> None:
        duration_ms = (time.perf_counter() - started) * 1000.0
        method, route = str(scope["method"]), route_template(scope)
        log.log(
            logging.ERROR if failed else logging.INFO,
            "%s %s %d %.1f ms",
            method,
            route,
            status,
            duration_ms,
            extra={
                "method": method,
                "route": route,
                "path": str(scope.get("path", "")),
                "status": status,
                "duration_ms": round(duration_ms, 2),
            },
            exc_info=failed,
        )
