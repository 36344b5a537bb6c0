"""The viewer's front door: nothing of viser is reachable without a valid viewer link.

viser has no login and serves its page and its websocket on one port to anyone. So viser listens
on 127.0.0.1 only (an ephemeral port) and the gate takes the public port:

- ``GET /view/<ticket>``: the gate asks the API whether the ticket is valid; yes: viser's page,
  no: 403. Any other path: 403 or 404, never viser.
- websocket ``/view/<ticket>`` (the page connects to its own URL): the same check, then frames
  are relayed both ways to viser, the ticket kept in the path so the viewer loads that
  comparison for that connection alone (and checks the ticket with the API once more).
"""

from __future__ import annotations

import asyncio
import contextlib
import gzip
import http
import logging
import re
from collections.abc import Awaitable, Callable
from pathlib import Path

import websockets
from websockets.asyncio.client import connect
from websockets.asyncio.connection import Connection
from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.datastructures import Headers
from websockets.http11 import Request, Response

log = logging.getLogger("tubewatch.viewer.gate")

VIEW_PATH = re.compile(r"/view/([A-Za-z0-9._-]{1,256})/?")
REFUSED_PAGE = (
    "<!doctype html><meta charset='utf-8'><title>TubeWatch viewer</title>"
    "<body style='font-family:sans-serif;margin:3em'><h1>Viewer link refused</h1>"
    "<p>{reason}</p><p>Open the 3D view from the TubeWatch dashboard: it asks the server for a "
    "fresh, short-lived link.</p></body>"
)
SECURITY_HEADERS = {
    "Cache-Control": "no-store",
    "Referrer-Policy": "no-referrer",
    "X-Content-Type-Options": "nosniff",
    "Cross-Origin-Opener-Policy": "same-origin",
}


def framing_headers(dashboard_origin: str) -> dict[str, str]:
    """Who may frame the viewer: the dashboard it belongs to (its iframe), nobody else.

    CSP frame-ancestors names the dashboard's origin; X-Frame-Options, for browsers without
    it, can name none but the page's own, so it says SAMEORIGIN (browsers that know
    frame-ancestors ignore it).
    """
    ancestors = " ".join(dict.fromkeys(["'self'", dashboard_origin.rstrip("/")]))
    return {
        "Content-Security-Policy": f"frame-ancestors {ancestors}; object-src 'none'; "
        "base-uri 'none'; form-action 'none'",
        "X-Frame-Options": "SAMEORIGIN",
    }


def origin_of(url: str) -> str:
    """scheme://host[:port] of a URL (the dashboard's origin is the API's)."""
    from urllib.parse import urlsplit

    parts = urlsplit(url)
    return f"{parts.scheme}://{parts.netloc}"


TicketCheck = Callable[[str], Awaitable[bool]]


def viser_page() -> bytes:
    """viser's client, one self-contained HTML file in its wheel (works offline)."""
    import viser

    return (Path(viser.__file__).parent / "client" / "build" / "index.html").read_bytes()


def ticket_of(path: str) -> str | None:
    """The ticket in a request path ``/view/<ticket>[?query]``, or None."""
    match = VIEW_PATH.fullmatch(path.partition("?")[0])
    return match.group(1) if match else None


def _html(status: http.HTTPStatus, body: str, security: dict[str, str]) -> Response:
    data = body.encode("utf-8")
    headers = Headers(
        {"Content-Type": "text/html; charset=utf-8", "Content-Length": str(len(data))}
    )
    headers.update(security)
    return Response(status.value, status.phrase, headers, data)


class Gate:
    """Serves ``/view/<ticket>`` on (host, port) and relays to viser at 127.0.0.1:upstream_port."""

    def __init__(
        self,
        check: TicketCheck,
        upstream_port: int,
        host: str,
        port: int,
        dashboard_origin: str = "'self'",
    ) -> None:
        self.check, self.upstream_port = check, upstream_port
        self.host, self.port = host, port
        self.headers = {**SECURITY_HEADERS, **framing_headers(dashboard_origin)}
        """Every answer's: who may frame the viewer is the dashboard (``dashboard_origin``)."""
        self._page = viser_page()
        self._page_gz = gzip.compress(self._page)
        self._server: Server | None = None

    async def _process_request(
        self, connection: ServerConnection, request: Request
    ) -> Response | None:
        ticket = ticket_of(request.path)
        upgrade = request.headers.get("Upgrade", "").lower() == "websocket"
        if ticket is None:
            status = http.HTTPStatus.FORBIDDEN if not upgrade else http.HTTPStatus.NOT_FOUND
            reason = "This address needs a viewer link."
            return _html(status, REFUSED_PAGE.format(reason=reason), self.headers)
        try:
            valid = await self.check(ticket)
        except Exception:  # the API is down or broken: fail closed
            log.exception("could not check a viewer ticket with the API")
            return _html(
                http.HTTPStatus.SERVICE_UNAVAILABLE,
                REFUSED_PAGE.format(reason="The TubeWatch API could not be reached."),
                self.headers,
            )
        if not valid:
            return _html(
                http.HTTPStatus.FORBIDDEN,
                REFUSED_PAGE.format(reason="This viewer link is invalid or has expired."),
                self.headers,
            )
        if upgrade:
            return None  # go on with the websocket handshake
        use_gzip = "gzip" in request.headers.get("Accept-Encoding", "")
        body = self._page_gz if use_gzip else self._page
        headers = Headers(
            {
                "Content-Type": "text/html; charset=utf-8",
                "Content-Length": str(len(body)),
                "Content-Encoding": "gzip" if use_gzip else "identity",
            }
        )
        headers.update(self.headers)
        return Response(200, "OK", headers, body)

    async def _relay(self, browser: ServerConnection) -> None:
        path = browser.request.path if browser.request else "/"
        protocols = [browser.subprotocol] if browser.subprotocol else None
        async with connect(
            f"ws://127.0.0.1:{self.upstream_port}{path}",
            subprotocols=protocols,
            max_size=None,
            compression=None,
            open_timeout=10,
        ) as viser_side:

            async def pump(src: Connection, dst: Connection) -> None:
                async for message in src:
                    await dst.send(message)

            tasks = [
                asyncio.create_task(pump(browser, viser_side)),
                asyncio.create_task(pump(viser_side, browser)),
            ]
            _, pending = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
            for task in pending:
                task.cancel()
            for task in tasks:
                with contextlib.suppress(asyncio.CancelledError, websockets.ConnectionClosed):
                    await task

    async def start(self) -> None:
        self._server = await serve(
            self._relay,
            self.host,
            self.port,
            process_request=self._process_request,
            select_subprotocol=lambda _, offered: next(
                (p for p in offered if p.startswith("viser-v")), None
            ),
            max_size=None,
            compression=None,
        )
        sockets = self._server.sockets
        if sockets:
            self.port = int(next(iter(sockets)).getsockname()[1])

    async def close(self) -> None:
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()
