"""The HTTP API, version 1, under /api/v1."""

from fastapi import APIRouter

from backend.routes import (
    alarms,
    anomalies,
    comparisons,
    dashboard,
    health,
    scans,
    segments,
    stream,
    tokens,
    tubes,
    webhooks,
)

api_router = APIRouter(prefix="/api/v1")
for module in (health, tokens, tubes, segments, scans, comparisons, anomalies):
    api_router.include_router(module.router)
api_router.include_router(dashboard.router)
api_router.include_router(stream.router)
api_router.include_router(alarms.router)
api_router.include_router(webhooks.router)
