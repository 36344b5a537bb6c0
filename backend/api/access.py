"""Every HTTP request's id, its one access log line and its metrics, from one measurement.

The id is the caller's ``X-Request-ID`` when it is sane (``backend.core.logs.new_request_id``),
else a fresh one; it is returned in the answer's ``X-Request-ID`` and carried by every log line
written while the request runs, and by the comparison job it queues. The access line
(logger ``tubewatch.access``) names the method, the route template, the path, the status and
the duration; the same method, template, status and duration go to the app's request counter
and latency histogram (``backend.services.metrics.ApiMetrics``), so the log and /metrics
never disagree about a request.
"""

from __future__ import annotations

import logging
import time

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from backend.core.logs import REQUEST_ID_HEADER, log_context, new_request_id
from backend.services.metrics import ApiMetrics

log = logging.getLogger("tubewatch.access")
_HEADER = REQUEST_ID_HEADER.lower().encode()


class RequestAccess:
    """ASGI middleware, outermost: the request id for the whole request, then the access line
    and the request's metrics. A WebSocket gets the id only (a stream is not a request: its
    own series are ``tubewatch_stream_*``)."""

    def __init__(self, app: ASGIApp, metrics: ApiMetrics) -> None:
        self.app, self.metrics = app, metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        incoming = dict(scope.get("headers", [])).get(_HEADER, b"").decode("latin-1")
        rid = new_request_id(incoming)
        if scope["type"] == "websocket":
            with log_context(request=rid):
                await self.app(scope, receive, send)
            return
        started = time.perf_counter()
        status = 500  # what the server's error handler answers when the app raises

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
                self._record(scope, status, started, failed=True)
                raise
            self._record(scope, status, started, failed=False)

    def _record(self, scope: Scope, status: int, started: float, *, failed: bool) -> None:
        seconds = time.perf_counter() - started
        method, route = str(scope["method"]), route_template(scope)
        self.metrics.observe_request(method, route, status, seconds)
        duration_ms = seconds * 1000.0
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


def route_template(scope: Scope) -> str:
    """The matched route's template with the prefix of the router it is included by
    (``/api/v1`` + ``/tubes/{tube_id}``); a mount's path; else ``unmatched`` (so scanners of
    random paths cannot grow the metrics' label set)."""
    path = getattr(scope.get("route"), "path", None)
    if not path:
        root = str(scope.get("root_path", "") or "")
        return root or "unmatched"
    depth = len(path.strip("/").split("/")) if path.strip("/") else 0
    parts = str(scope["path"]).rstrip("/").split("/")
    prefix = "/".join(parts[: len(parts) - depth]) if depth else str(scope["path"]).rstrip("/")
    return f"{prefix}{path}" if not path.startswith(prefix + "/") else path
