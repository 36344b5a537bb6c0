"""The HTTP API, version 1, under /api/v1: one module of thin routes per resource."""

from fastapi import APIRouter

from backend.api.problems import PROBLEM_RESPONSES
from backend.api.routes import (
    alarms,
    anomalies,
    comparisons,
    health,
    history,
    movers,
    reports,
    scans,
    segments,
    stream,
    tokens,
    tubes,
    viewer,
    webhooks,
)

api_router = APIRouter(prefix="/api/v1", responses=PROBLEM_RESPONSES)
for module in (health, tokens, movers, tubes, segments, scans, comparisons, anomalies):
    api_router.include_router(module.router)
for module in (viewer, reports, stream, alarms, webhooks, history):
    api_router.include_router(module.router)
