"""Liveness and readiness for people and for container health checks (no token needed).

``/health/live``: the process answers (no dependency is asked). ``/health/ready``: the database
answers and is migrated, the broker is reachable and the file store (local or S3) usable, 200 or
503; its details only for an admin.
``/health``: the older route, ok or degraded (200 or 503) for anyone; an admin also gets the
checks beside the status, as the route always gave them (scripts and the demo wait on its
worker count with an admin token).
"""

from fastapi import APIRouter, Response

from backend.api.deps import ContextDep, IsAdminDep
from backend.api.edge import BoundedRoute
from backend.schemas import HealthPublic, HealthStatusPublic, LivePublic, ReadinessPublic
from backend.services.health import check_health

router = APIRouter(tags=["health"], route_class=BoundedRoute)


@router.get("/health", response_model=HealthPublic | HealthStatusPublic)
def health(
    ctx: ContextDep, is_admin: IsAdminDep, response: Response
) -> HealthPublic | HealthStatusPublic:
    """200 ``ok`` when the database answers and is migrated and the broker is reachable, else
    503 ``degraded``. An admin token also gets the checks: mode, database, migrations, broker,
    live workers and version; any other caller, a bad token included, the status only."""
    report = check_health(ctx)
    if report.status != "ok":
        response.status_code = 503
    return report if is_admin else HealthStatusPublic(status=report.status)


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
