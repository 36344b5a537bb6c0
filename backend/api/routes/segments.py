"""A segment: its scans (history and current reference), comparisons, anomalies and tube data."""

import sqlalchemy as sa
from fastapi import APIRouter, Request, Response
from starlette.concurrency import run_in_threadpool

from backend.api.deps import (
    AdminUser,
    ContextDep,
    Id,
    Limit,
    MoverUser,
    OperatorUser,
    SessionDep,
    Skip,
)
from backend.api.edge import BoundedRoute, multipart_file_body
from backend.core.db import get_or_404, page
from backend.models import Anomaly, Comparison, Scan, Segment
from backend.schemas import (
    AnomaliesPublic,
    AnomalyPublic,
    ComparisonCreate,
    ComparisonPublic,
    ComparisonsPublic,
    ReviewStatus,
    ScansPublic,
    ScanUploadPublic,
    SegmentPublic,
    SegmentReference,
    TubeInfoPublic,
)
from backend.services.comparisons import comparison_public, enqueue, new_comparison
from backend.services.history import change_reference
from backend.services.quotas import check_comparison_quota, check_upload_quota
from backend.services.scans import scan_public
from backend.services.tubes import segment_public
from backend.services.uploads import ingest_upload, receive_upload

router = APIRouter(prefix="/segments", tags=["segments"], route_class=BoundedRoute)

UPLOAD_BODY = multipart_file_body(
    kind={"type": "string", "enum": ["reference", "comparison", "auto"]},
    mover_id={"type": "integer", "description": "The mover that scanned it: its sensor geometry"},
    mover_run_id={"type": "string"},
    captured_at={"type": "string", "format": "date-time"},
    sensor={"type": "string", "description": "JSON object"},
)


@router.get("/{segment_id}", response_model=SegmentPublic)
def read(session: SessionDep, _: OperatorUser, segment_id: Id) -> SegmentPublic:
    return segment_public(session, get_or_404(session, Segment, segment_id))


@router.put("/{segment_id}/reference", response_model=SegmentPublic)
def put_reference(
    session: SessionDep, token: AdminUser, segment_id: Id, data: SegmentReference
) -> SegmentPublic:
    """Make one of the segment's earlier scans its current reference (kept on record, with
    ``reason``; ``POST .../rebaseline`` accepts a finished comparison instead)."""
    segment = get_or_404(session, Segment, segment_id)
    scan = get_or_404(session, Scan, data.scan_id)
    change_reference(session, segment, scan, reason=data.reason, token=token)
    session.commit()
    return segment_public(session, segment)


@router.post(
    "/{segment_id}/scans",
    response_model=ScanUploadPublic,
    status_code=201,
    openapi_extra=UPLOAD_BODY,
    responses={200: {"description": "The same file was a scan of this segment already"}},
)
async def upload_scan(
    request: Request,
    response: Response,
    ctx: ContextDep,
    session: SessionDep,
    token: MoverUser,
    segment_id: Id,
) -> ScanUploadPublic:
    """Upload a PCD, PLY, LAS/LAZ or NPZ scan (multipart: ``file``, ``kind``, metadata).

    A comparison scan of a segment with a reference queues a comparison by itself; the
    answer's ``comparison`` says which.
    """
    await run_in_threadpool(get_or_404, session, Segment, segment_id)
    await run_in_threadpool(check_upload_quota, session, ctx.settings, token)
    # The body may take minutes: hold no database connection meanwhile (the session takes a
    # new one when it is used again, and the segment is read again then).
    await run_in_threadpool(session.close)
    received = await receive_upload(request, ctx.storage, ctx.settings)
    try:
        segment = await run_in_threadpool(get_or_404, session, Segment, segment_id)
    except BaseException:
        assert received.temp_path is not None
        received.temp_path.unlink(missing_ok=True)
        raise
    try:
        added = await run_in_threadpool(ingest_upload, ctx, session, segment, received, token)
    finally:
        assert received.temp_path is not None
        received.temp_path.unlink(missing_ok=True)
    answer = added.answer
    queued = added.comparison_id
    if queued is not None and not await run_in_threadpool(enqueue, ctx, queued):
        answer.note += "; the broker is unreachable now, a worker sends it when it starts"
    if answer.duplicate:
        response.status_code = 200
    return answer


@router.get("/{segment_id}/scans", response_model=ScansPublic)
def list_scans(
    session: SessionDep, _: OperatorUser, segment_id: Id, skip: Skip = 0, limit: Limit = 100
) -> ScansPublic:
    """The segment's scan history, newest first."""
    segment = get_or_404(session, Segment, segment_id)
    query = sa.select(Scan).where(Scan.segment_id == segment_id).order_by(Scan.id.desc())
    rows, count = page(session, query, skip, limit)
    return ScansPublic(data=[scan_public(s, segment) for s in rows], count=count)


@router.post("/{segment_id}/comparisons", response_model=ComparisonPublic, status_code=202)
def request_comparison(
    ctx: ContextDep,
    session: SessionDep,
    token: OperatorUser,
    segment_id: Id,
    data: ComparisonCreate,
) -> ComparisonPublic:
    """Queue a comparison of one of the segment's scans with its reference (202: a job)."""
    segment = get_or_404(session, Segment, segment_id)
    check_comparison_quota(session, ctx.settings, token)
    scan = get_or_404(session, Scan, data.scan_id)
    reference = (
        get_or_404(session, Scan, data.reference_scan_id) if data.reference_scan_id else None
    )
    comparison = new_comparison(
        ctx,
        session,
        segment,
        scan,
        data.threshold_m,
        data.params,
        trigger="api",
        token=token,
        reference=reference,
    )
    session.commit()
    enqueue(ctx, comparison.id)
    return comparison_public(session, comparison)


@router.get("/{segment_id}/comparisons", response_model=ComparisonsPublic)
def list_comparisons(
    session: SessionDep, _: OperatorUser, segment_id: Id, skip: Skip = 0, limit: Limit = 100
) -> ComparisonsPublic:
    get_or_404(session, Segment, segment_id)
    query = (
        sa.select(Comparison)
        .where(Comparison.segment_id == segment_id)
        .order_by(Comparison.id.desc())
    )
    rows, count = page(session, query, skip, limit)
    return ComparisonsPublic(data=[comparison_public(session, c) for c in rows], count=count)


@router.get("/{segment_id}/anomalies", response_model=AnomaliesPublic)
def anomaly_history(
    session: SessionDep,
    _: OperatorUser,
    segment_id: Id,
    review_status: ReviewStatus | None = None,
    skip: Skip = 0,
    limit: Limit = 100,
) -> AnomaliesPublic:
    """The segment's anomalies across all its comparisons, newest comparison first."""
    get_or_404(session, Segment, segment_id)
    query = sa.select(Anomaly).where(Anomaly.segment_id == segment_id)
    if review_status is not None:
        query = query.where(Anomaly.review_status == review_status)
    query = query.order_by(Anomaly.comparison_id.desc(), Anomaly.index)
    rows, count = page(session, query, skip, limit)
    return AnomaliesPublic(data=[AnomalyPublic.model_validate(a) for a in rows], count=count)


@router.get("/{segment_id}/tube", response_model=TubeInfoPublic)
def tube_information(session: SessionDep, _: OperatorUser, segment_id: Id) -> TubeInfoPublic:
    """Gradient, diameter, ovality and envelope clearance from the latest finished comparison."""
    get_or_404(session, Segment, segment_id)
    latest = session.scalar(
        sa.select(Comparison)
        .where(Comparison.segment_id == segment_id, Comparison.status == "done")
        .order_by(Comparison.finished_at.desc(), Comparison.id.desc())
        .limit(1)
    )
    return TubeInfoPublic(
        segment_id=segment_id,
        comparison_id=latest.id if latest else None,
        measured_at=latest.finished_at if latest else None,
        summary=latest.tube_summary if latest else None,
    )
