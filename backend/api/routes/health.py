"""Liveness and readiness for people and for container health checks (no token needed).

``/health/live``: the process answers (no dependency is asked). ``/health/ready``: the database
answers and is migrated, the broker is reachable and the file store (local or S3) usable, 200 or
503; its details only for an admin.
``/health``: the older answer with the details for anyone (scripts and the demo wait on it).
"""

from fastapi import APIRouter, Response

from backend.api.deps import ContextDep, IsAdminDep
from backend.api.edge import BoundedRoute
from backend.schemas import HealthPublic, LivePublic, ReadinessPublic
from backend.services.health import check_health

router = APIRouter(tags=["health"], route_class=BoundedRoute)


@router.get("/health", response_model=HealthPublic)
def health(ctx: ContextDep, response: Response) -> HealthPublic:
    """200 when the database answers and is migrated, 503 otherwise; counts live workers."""
    report = check_health(ctx)
    if report.status != "ok":
        response.status_code = 503
    return report


@router.get("/health/live", response_model=LivePublic)
def live() -> LivePublic:
    """200 while the process serves requests; asks no database, broker or worker."""
    return LivePublic()


@router.get("/health/ready", response_model=ReadinessPublic, response_model_exclude_none=True)
def ready(ctx: ContextDep, is_admin: IsAdminDep, response: Response) -> ReadinessPublic:
    """200 when the database answers and is migrated, the broker is reachable and the store
    usable, else 503. Anyone learns ready or not; an admin token also gets the checks (mode,
    broker, storage, workers, version). Live workers are reported, not required: without
    them uploads still queue."""
    report = check_health(ctx)
    if report.status != "ok":
        response.status_code = 503
    return ReadinessPublic(
        status="ready" if report.status == "ok" else "not ready",
        details=report if is_admin else None,
    )
