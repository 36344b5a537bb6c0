"""The FastAPI application (OpenAPI at /docs). ``create_app(settings)`` builds one."""

from __future__ import annotations

from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse

import tubewatch
from backend.context import ServiceContext
from backend.db import ensure_migrated
from backend.ingest import UploadError
from backend.routes import api_router
from backend.routes.dashboard import mount_dashboard
from backend.services import ServiceError
from backend.settings import Settings, get_settings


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
        app.state.ctx = ctx
        yield
        ctx.close()

    app = FastAPI(
        title="TubeWatch",
        version=tubewatch.__version__,
        description="Hyperloop tube scans in, anomaly alarms out. Bearer tokens with roles "
        "mover, operator and admin; create the first admin token with "
        "`tubewatch token create --role admin`.",
        lifespan=lifespan,
    )

    @app.exception_handler(ServiceError)
    async def _service_error(_: Request, exc: ServiceError) -> JSONResponse:
        return JSONResponse({"detail": exc.detail}, status_code=exc.status_code)

    @app.exception_handler(UploadError)
    async def _upload_error(_: Request, exc: UploadError) -> JSONResponse:
        return JSONResponse({"detail": exc.detail}, status_code=exc.status_code)

    app.include_router(api_router)
    mount_dashboard(app)
    return app
