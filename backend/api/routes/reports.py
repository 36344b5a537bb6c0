"""Reports of one comparison for people: the deviation profile, the tube's profiles, CSV, PDF."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Query, Response

from backend.api.deps import ContextDep, Id, OperatorUser, SessionDep
from backend.api.edge import BoundedRoute
from backend.core.db import get_or_404
from backend.models import Comparison
from backend.schemas import DeviationProfilePublic
from backend.services.comparisons import anomalies_of
from backend.services.reports import (
    anomalies_csv,
    comparison_pdf,
    comparison_profile,
    report_context,
    tube_profile,
)

router = APIRouter(prefix="/comparisons", tags=["dashboard"], route_class=BoundedRoute)


@router.get("/{comparison_id}/deviation-profile", response_model=DeviationProfilePublic)
def deviation_along_chainage(
    ctx: ContextDep,
    session: SessionDep,
    _: OperatorUser,
    comparison_id: Id,
    bin_m: Annotated[float, Query(gt=0.01, le=100.0)] = 0.25,
) -> DeviationProfilePublic:
    """|deviation| of both clouds per chainage bin (max and 95th percentile, mm)."""
    comparison = get_or_404(session, Comparison, comparison_id)
    return comparison_profile(ctx, session, comparison, bin_m)


@router.get("/{comparison_id}/tube-profile")
def read_tube_profile(
    ctx: ContextDep, session: SessionDep, _: OperatorUser, comparison_id: Id
) -> dict[str, Any]:
    """The tube's per-step profiles (diameter, gradient, ...) with chainage in the tube's."""
    comparison = get_or_404(session, Comparison, comparison_id)
    profile = tube_profile(ctx, session, comparison, required=True)
    return {"comparison_id": comparison_id, **(profile or {})}


@router.get("/{comparison_id}/report.csv", response_class=Response)
def report_csv(session: SessionDep, _: OperatorUser, comparison_id: Id) -> Response:
    """The comparison's anomalies with their review, one row each."""
    get_or_404(session, Comparison, comparison_id)
    return Response(
        anomalies_csv(anomalies_of(session, comparison_id)),
        media_type="text/csv; charset=utf-8",
        headers={"Content-Disposition": f'attachment; filename="comparison-{comparison_id}.csv"'},
    )


@router.get("/{comparison_id}/report.pdf", response_class=Response)
def report_pdf(
    ctx: ContextDep, session: SessionDep, _: OperatorUser, comparison_id: Id
) -> Response:
    """A PDF: registration quality, anomalies, deviation along chainage, tube profiles."""
    comparison = get_or_404(session, Comparison, comparison_id)
    return Response(
        comparison_pdf(report_context(ctx, session, comparison)),
        media_type="application/pdf",
        headers={"Content-Disposition": f'attachment; filename="comparison-{comparison_id}.pdf"'},
    )
