"""Liveness and readiness for people and for container health checks (no token needed)."""

from fastapi import APIRouter, Response

from backend.api.deps import ContextDep
from backend.api.edge import BoundedRoute
from backend.schemas import HealthPublic
from backend.services.health import check_health

router = APIRouter(tags=["health"], route_class=BoundedRoute)


@router.get("/health", response_model=HealthPublic)
def health(ctx: ContextDep, response: Response) -> HealthPublic:
    """200 when the database answers and is migrated, 503 otherwise; counts live workers."""
    report = check_health(ctx)
    if report.status != "ok":
        response.status_code = 503
    return report
