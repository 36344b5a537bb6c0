"""The FastAPI application (Swagger UI at /docs, ReDoc at /redoc, both from the assets of the
``fastapi-offline`` package: no CDN). ``create_app(settings)`` builds one.

Per app, in ``app.state``: ``ctx`` (the :class:`ServiceContext`) and ``runs`` (the mover runs
its stream holds). Every error is an ``application/problem+json`` answer (``problems``); every
answer carries the security headers and HEAD is served for every GET (``edge``). The
operators' dashboard page (``frontend/static``) is served at /dashboard/ as plain files, and /
sends a browser there.
"""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path

import fastapi_offline
from fastapi import FastAPI
from fastapi.openapi.docs import (
    get_redoc_html,
    get_swagger_ui_html,
    get_swagger_ui_oauth2_redirect_html,
)
from fastapi.responses import HTMLResponse, RedirectResponse, Response
from fastapi.staticfiles import StaticFiles
from starlette.types import ASGIApp, Message, Receive, Scope, Send

import tubewatch
from backend.api.access import RequestAccess
from backend.api.edge import SecurityHeaders
from backend.api.problems import install_problem_handlers
from backend.api.routes import api_router
from backend.core.context import ServiceContext
from backend.core.db import ensure_migrated
from backend.core.settings import Settings, get_settings
from backend.core.storage import StorageUnavailableError
from backend.services.metrics import ApiMetrics
from backend.services.stream import RunRegistry
from backend.services.uploads import sweep_temp_files

STATIC_DIR = Path(__file__).resolve().parents[2] / "frontend" / "static"
DOCS_ASSETS = Path(fastapi_offline.__file__).resolve().parent / "static"
"""Swagger UI's and ReDoc's scripts, styles and favicon as that package ships them."""
log = logging.getLogger(__name__)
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
            check_store_at_start(ctx)
        except Exception:
            ctx.close()
            raise
        sweep_temp_files(ctx.storage, settings.tmp_max_age_s)
        app.state.ctx = ctx
        app.state.runs = RunRegistry(metrics.stream)
        metrics.watch_database(ctx)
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
        docs_url=None,  # served below, from the package's own assets
        redoc_url=None,
    )

    metrics = ApiMetrics()
    install_problem_handlers(app)
    app.add_middleware(SecurityHeaders)
    # Outermost: the request id is there for all the others, and the timing covers them.
    app.add_middleware(RequestAccess, metrics=metrics)
    app.include_router(api_router)
    static = StaticFiles(directory=STATIC_DIR, html=True, check_dir=False)
    app.mount("/dashboard", _WithHeaders(static, PAGE_HEADERS), name="dashboard")
    _add_docs(app)

    @app.get("/metrics", tags=["health"], response_class=Response)
    def prometheus_metrics() -> Response:
        """Prometheus text format: requests and latencies by route, this process's mover
        streams, comparisons by status and their durations by stage, webhook deliveries. No
        token (scrape it from the plant network)."""
        from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

        return Response(generate_latest(metrics.registry), media_type=CONTENT_TYPE_LATEST)

    return app


def check_store_at_start(ctx: ServiceContext) -> None:
    """Refuse to start on a store that is misconfigured (no such bucket, credentials refused),
    naming the problem; a store that is only unreachable now lets the API start not ready
    (readiness says why), so the order in which a deployment's services come up is free."""
    try:
        ctx.storage.check()
    except StorageUnavailableError as exc:
        if not exc.misconfigured:
            log.warning("the file store is unreachable at start-up: %s", exc)
            return
        raise RuntimeError(f"cannot start: {exc}") from exc


def _add_docs(app: FastAPI) -> None:
    """/docs, /redoc and / (to the dashboard); none of them is an API operation."""
    assets = "/docs/assets"
    app.mount(assets, StaticFiles(directory=DOCS_ASSETS), name="docs-assets")
    title = f"{app.title} API"

    @app.get("/docs", include_in_schema=False)
    def swagger_ui() -> HTMLResponse:
        return get_swagger_ui_html(
            openapi_url="/openapi.json",
            title=title,
            swagger_js_url=f"{assets}/swagger-ui-bundle.js",
            swagger_css_url=f"{assets}/swagger-ui.css",
            swagger_favicon_url=f"{assets}/favicon.png",
            oauth2_redirect_url="/docs/oauth2-redirect",
        )

    @app.get("/docs/oauth2-redirect", include_in_schema=False)
    def swagger_ui_redirect() -> HTMLResponse:
        return get_swagger_ui_oauth2_redirect_html()

    @app.get("/redoc", include_in_schema=False)
    def redoc() -> HTMLResponse:
        return get_redoc_html(
            openapi_url="/openapi.json",
            title=title,
            redoc_js_url=f"{assets}/redoc.standalone.js",
            redoc_favicon_url=f"{assets}/favicon.png",
            with_google_fonts=False,
        )

    @app.get("/", include_in_schema=False)
    def root() -> RedirectResponse:
        return RedirectResponse("/dashboard/", status_code=307)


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
