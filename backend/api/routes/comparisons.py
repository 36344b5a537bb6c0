"""A comparison job: status and progress, its anomalies and its artefacts for the viewer."""

from typing import Annotated

import sqlalchemy as sa
from fastapi import APIRouter, Path
from fastapi.responses import FileResponse, Response

from backend.api.deps import ContextDep, Id, Limit, OperatorUser, SessionDep, Skip
from backend.api.edge import BoundedRoute
from backend.api.stored import stored_file_response
from backend.core.db import get_or_404, page
from backend.models import Anomaly, Comparison
from backend.schemas import AnomaliesPublic, AnomalyPublic, ComparisonPublic
from backend.services.comparisons import artefact_of, comparison_public
from backend.services.exports import ExportFormat, comparison_export

router = APIRouter(prefix="/comparisons", tags=["comparisons"], route_class=BoundedRoute)


@router.get("/{comparison_id}", response_model=ComparisonPublic)
def read(session: SessionDep, _: OperatorUser, comparison_id: Id) -> ComparisonPublic:
    return comparison_public(session, get_or_404(session, Comparison, comparison_id))


@router.get("/{comparison_id}/anomalies", response_model=AnomaliesPublic)
def anomalies(
    session: SessionDep, _: OperatorUser, comparison_id: Id, skip: Skip = 0, limit: Limit = 1000
) -> AnomaliesPublic:
    get_or_404(session, Comparison, comparison_id)
    query = sa.select(Anomaly).where(Anomaly.comparison_id == comparison_id).order_by(Anomaly.index)
    rows, count = page(session, query, skip, limit)
    return AnomaliesPublic(data=[AnomalyPublic.model_validate(a) for a in rows], count=count)


@router.get("/{comparison_id}/artefacts/{name}", response_class=FileResponse)
def artefact(
    ctx: ContextDep,
    session: SessionDep,
    _: OperatorUser,
    comparison_id: Id,
    name: Annotated[str, Path(max_length=64, pattern=r"^[a-z][a-z0-9_-]*$")],
) -> Response:
    """A stored artefact: ``viewer`` (NPZ for the 3D viewer) or ``aligned`` (the aligned scan)."""
    found = artefact_of(session, get_or_404(session, Comparison, comparison_id), name)
    return stored_file_response(
        ctx,
        found.path,
        f"artefact {name!r} of comparison {comparison_id}",
        media_type=found.media_type,
        filename=f"comparison-{comparison_id}-{name}{found.path[found.path.rfind('.') :]}",
        headers={"X-Content-SHA256": found.sha256},
    )


@router.get("/{comparison_id}/viewer.npz", response_class=FileResponse)
def viewer(ctx: ContextDep, session: SessionDep, user: OperatorUser, comparison_id: Id) -> Response:
    """The viewer's NPZ: reference_points, comparison_points (aligned), deviations, labels.

    Arrays are float32 in the segment's local frame (the reference scan's), see
    ``worker.comparison.VIEWER_KEYS``.
    """
    return artefact(ctx, session, user, comparison_id, "viewer")


@router.get("/{comparison_id}/export.{fmt}", response_class=FileResponse)
def export(
    ctx: ContextDep, session: SessionDep, _: OperatorUser, comparison_id: Id, fmt: ExportFormat
) -> Response:
    """The reference and the aligned comparison in one cloud for CloudCompare, PDAL or laspy:
    ``las`` / ``laz`` (LAS 1.4, extra bytes) or ``ply`` (scalar fields), with per point
    ``deviation_m``, ``label`` (0 unchanged, 1 appeared, 2 missing, 3 displaced), ``anomaly``
    (its index, -1 none) and ``source`` (1 reference, 2 comparison); reference frame, metres."""
    found = comparison_export(ctx, session, get_or_404(session, Comparison, comparison_id), fmt)
    return stored_file_response(
        ctx,
        found.path,
        f"the {fmt} export of comparison {comparison_id}",
        media_type=found.media_type,
        filename=f"comparison-{comparison_id}.{fmt}",
        headers={"X-Content-SHA256": found.sha256},
    )
