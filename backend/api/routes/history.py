"""History: anomaly tracks and their timelines, geometry over time, reference changes and
re-baselining, and a tube's overview (the dashboard's landing page)."""

import sqlalchemy as sa
from fastapi import APIRouter

from backend.api.deps import AdminUser, Id, Limit, OperatorUser, SessionDep, Skip
from backend.core.db import get_or_404, page
from backend.models import AnomalyTrack, Comparison, ReferenceChange, Segment, Tube
from backend.schemas import (
    AnomalyTrackHistoryPublic,
    AnomalyTracksPublic,
    GeometryHistoryPublic,
    RebaselineCreate,
    ReferenceChangePublic,
    ReferenceChangesPublic,
    TrackStatus,
    TubeOverviewPublic,
)
from backend.services.history import (
    geometry_history,
    rebaseline,
    track_history,
    track_public,
    tube_overview,
)

router = APIRouter(tags=["history"])


@router.get("/tubes/{tube_id}/overview", response_model=TubeOverviewPublic)
def overview(session: SessionDep, _: OperatorUser, tube_id: Id) -> TubeOverviewPublic:
    """Every segment along the tube: its last run, open alarm, tracked anomalies and trend."""
    return tube_overview(session, get_or_404(session, Tube, tube_id))


@router.get("/segments/{segment_id}/tracks", response_model=AnomalyTracksPublic)
def list_tracks(
    session: SessionDep,
    _: OperatorUser,
    segment_id: Id,
    status: TrackStatus | None = None,
    skip: Skip = 0,
    limit: Limit = 100,
) -> AnomalyTracksPublic:
    """The objects followed through the segment's runs, newest sighting first."""
    get_or_404(session, Segment, segment_id)
    query = sa.select(AnomalyTrack).where(AnomalyTrack.segment_id == segment_id)
    if status is not None:
        query = query.where(AnomalyTrack.status == status)
    query = query.order_by(AnomalyTrack.last_seen_at.desc(), AnomalyTrack.id.desc())
    rows, count = page(session, query, skip, limit)
    return AnomalyTracksPublic(data=[track_public(session, t) for t in rows], count=count)


@router.get("/tracks/{track_id}", response_model=AnomalyTrackHistoryPublic)
def read_track(session: SessionDep, _: OperatorUser, track_id: Id) -> AnomalyTrackHistoryPublic:
    """A tracked object and its timeline (new, persisting, growing, then gone or accepted)."""
    return track_history(session, get_or_404(session, AnomalyTrack, track_id))


@router.get("/segments/{segment_id}/geometry-history", response_model=GeometryHistoryPublic)
def read_geometry_history(
    session: SessionDep, _: OperatorUser, segment_id: Id
) -> GeometryHistoryPublic:
    """Diameter and ovality (circular), width and height (rectangular), gradient and
    clearance, run by run."""
    points = geometry_history(session, get_or_404(session, Segment, segment_id))
    return GeometryHistoryPublic(segment_id=segment_id, data=points, count=len(points))


@router.get("/segments/{segment_id}/reference-history", response_model=ReferenceChangesPublic)
def reference_history(
    session: SessionDep, _: OperatorUser, segment_id: Id, skip: Skip = 0, limit: Limit = 100
) -> ReferenceChangesPublic:
    """Every reference the segment had, newest first, with who chose it and why."""
    get_or_404(session, Segment, segment_id)
    query = (
        sa.select(ReferenceChange)
        .where(ReferenceChange.segment_id == segment_id)
        .order_by(ReferenceChange.id.desc())
    )
    rows, count = page(session, query, skip, limit)
    return ReferenceChangesPublic(
        data=[ReferenceChangePublic.model_validate(r) for r in rows], count=count
    )


@router.post(
    "/segments/{segment_id}/rebaseline", response_model=ReferenceChangePublic, status_code=201
)
def accept_as_reference(
    session: SessionDep, token: AdminUser, segment_id: Id, data: RebaselineCreate
) -> ReferenceChangePublic:
    """Accept a finished comparison's scan as the new reference (after maintenance, say);
    the old reference and the reason stay on record."""
    segment = get_or_404(session, Segment, segment_id)
    comparison = get_or_404(session, Comparison, data.comparison_id)
    change = rebaseline(session, segment, comparison, data.reason, token)
    session.commit()
    return ReferenceChangePublic.model_validate(change)
