"""The FastAPI application (OpenAPI at /docs). ``create_app(settings)`` builds one.

Per app, in ``app.state``: ``ctx`` (the :class:`ServiceContext`) and ``runs`` (the mover runs
its stream holds). Every error is an ``application/problem+json`` answer (``problems``); every
answer carries the security headers and HEAD is served for every GET (``edge``). The
operators' dashboard page (``frontend/static``) is served at /dashboard/ as plain files.
"""

from __future__ import annotations

from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI
from fastapi.staticfiles import StaticFiles
from starlette.types import ASGIApp, Message, Receive, Scope, Send

import tubewatch
from backend.api.edge import SecurityHeaders
from backend.api.problems import install_problem_handlers
from backend.api.routes import api_router
from backend.core.context import ServiceContext
from backend.core.db import ensure_migrated
from backend.core.settings import Settings, get_settings
from backend.services.stream import RunRegistry
from backend.services.uploads import sweep_temp_files

STATIC_DIR = Path(__file__).resolve().parents[2] / "frontend" / "static"
PAGE_HEADERS = [(b"cache-control", b"no-cache")]
"""The dashboard's own; its policy and the other security headers are SecurityHeaders'."""


def create_app(settings: Settings | None = None) -> FastAPI:
    """The API for ``settings``; it refuses to start on an unmigrated database."""
    settings = settings or get_settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        ctx = ServiceContext.create(settings)
        try:
            ensure_migrated(settings, ctx.engine)
        except Exception:
            ctx.close()
            raise
        sweep_temp_files(ctx.storage, settings.tmp_max_age_s)
        app.state.ctx = ctx
        app.state.runs = RunRegistry()
        yield
        app.state.runs.close()
        ctx.close()

    app = FastAPI(
        title="TubeWatch",
        version=tubewatch.__version__,
        description="Hyperloop tube scans in, anomaly alarms out. Bearer tokens with roles "
        "mover, operator and admin; create the first admin token with "
        "`tubewatch token create --role admin`.",
        lifespan=lifespan,
    )

    install_problem_handlers(app)
    app.add_middleware(SecurityHeaders)
    app.include_router(api_router)
    static = StaticFiles(directory=STATIC_DIR, html=True, check_dir=False)
    app.mount("/dashboard", _WithHeaders(static, PAGE_HEADERS), name="dashboard")
    return app


class _WithHeaders:
    """An ASGI wrapper adding fixed headers to every response of the wrapped app."""

    def __init__(self, app: ASGIApp, headers: list[tuple[bytes, bytes]]) -> None:
        self.app, self.headers = app, headers

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        async def send_with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                message["headers"] = [*message.get("headers", []), *self.headers]
            await send(message)

        await self.app(scope, receive, send_with_headers)
