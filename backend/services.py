"""What the routes do, one function per action; routes only load, check and return.

Errors are :class:`ServiceError` with an HTTP status and a message naming the problem; the app
turns them into ``{"detail": ...}`` answers.
"""

from __future__ import annotations

import json
import logging
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, TypeVar

import sqlalchemy as sa
from pydantic import ValidationError
from sqlalchemy.orm import Session

from backend.broker import send_comparison
from backend.context import ServiceContext
from backend.ingest import ReceivedUpload
from backend.models import (
    Anomaly,
    ApiToken,
    Artefact,
    Comparison,
    Scan,
    Segment,
    Tube,
    utcnow,
)
from backend.scanfiles import ScanFileError, check_suffix, inspect_scan
from backend.schemas import (
    AnomalyReview,
    ComparisonPublic,
    ScanPublic,
    ScanUploadPublic,
    SegmentCreate,
    SegmentPublic,
    TubeCreate,
    TubePublic,
)

log = logging.getLogger(__name__)

UPLOAD_KINDS = ("reference", "comparison", "auto")
T = TypeVar("T")


class ServiceError(Exception):
    def __init__(self, status_code: int, detail: str) -> None:
        super().__init__(detail)
        self.status_code = status_code
        self.detail = detail


def not_found(what: str, ident: int) -> ServiceError:
    return ServiceError(404, f"{what} {ident} does not exist")


def get_or_404(session: Session, model: type[T], ident: int) -> T:
    obj = session.get(model, ident)
    if obj is None:
        raise not_found(getattr(model, "__tablename__", model.__name__).rstrip("s"), ident)
    return obj


# --- tubes and segments -----------------------------------------------------------------


def create_tube(session: Session, data: TubeCreate) -> Tube:
    name = data.name.strip()
    if session.scalar(sa.select(Tube.id).where(Tube.name == name)) is not None:
        raise ServiceError(409, f"a tube named {name!r} exists already")
    tube = Tube(name=name, description=data.description)
    session.add(tube)
    session.flush()
    return tube


def tube_public(session: Session, tube: Tube) -> TubePublic:
    count = session.scalar(sa.select(sa.func.count()).where(Segment.tube_id == tube.id)) or 0
    return TubePublic.model_validate(tube).model_copy(update={"segment_count": count})


def create_segment(session: Session, tube: Tube, data: SegmentCreate) -> Segment:
    name = data.name.strip()
    same_name = sa.select(Segment.id).where(Segment.tube_id == tube.id, Segment.name == name)
    if session.scalar(same_name) is not None:
        raise ServiceError(409, f"tube {tube.id} has a segment named {name!r} already")
    overlapping = session.scalar(
        sa.select(Segment).where(
            Segment.tube_id == tube.id,
            Segment.chainage_start_m < data.chainage_end_m,
            Segment.chainage_end_m > data.chainage_start_m,
        )
    )
    if overlapping is not None:
        raise ServiceError(
            409,
            f"chainage {data.chainage_start_m}..{data.chainage_end_m} m overlaps segment "
            f"{overlapping.id} ({overlapping.chainage_start_m}..{overlapping.chainage_end_m} m)",
        )
    segment = Segment(
        tube_id=tube.id,
        name=name,
        chainage_start_m=data.chainage_start_m,
        chainage_end_m=data.chainage_end_m,
    )
    session.add(segment)
    session.flush()
    return segment


def segment_public(session: Session, segment: Segment) -> SegmentPublic:
    scans = session.scalar(sa.select(sa.func.count()).where(Scan.segment_id == segment.id)) or 0
    latest = session.scalar(
        sa.select(sa.func.max(Comparison.id)).where(Comparison.segment_id == segment.id)
    )
    return SegmentPublic.model_validate(segment).model_copy(
        update={
            "length_m": segment.chainage_end_m - segment.chainage_start_m,
            "scan_count": scans,
            "latest_comparison_id": latest,
        }
    )


def set_reference(session: Session, segment: Segment, scan: Scan) -> None:
    if scan.segment_id != segment.id:
        raise ServiceError(
            422, f"scan {scan.id} belongs to segment {scan.segment_id}, not {segment.id}"
        )
    segment.reference_scan_id = scan.id


# --- scans ------------------------------------------------------------------------------


def scan_public(scan: Scan, segment: Segment) -> ScanPublic:
    return ScanPublic.model_validate(scan).model_copy(
        update={"is_reference": segment.reference_scan_id == scan.id}
    )


def _upload_metadata(fields: dict[str, str]) -> tuple[str, str | None, datetime | None, dict]:
    unknown = set(fields) - {"kind", "mover_run_id", "captured_at", "sensor"}
    if unknown:
        raise ServiceError(422, f"unknown form fields: {', '.join(sorted(unknown))}")
    kind = fields.get("kind", "auto").strip().lower() or "auto"
    if kind not in UPLOAD_KINDS:
        raise ServiceError(
            422, f"wrong kind {fields['kind']!r}: expected reference, comparison or auto"
        )
    run_id = fields.get("mover_run_id", "").strip() or None
    if run_id is not None and len(run_id) > 200:
        raise ServiceError(422, "mover_run_id is longer than 200 characters")
    captured_at = None
    if fields.get("captured_at", "").strip():
        try:
            captured_at = datetime.fromisoformat(fields["captured_at"].strip())
        except ValueError as exc:
            raise ServiceError(
                422, f"captured_at {fields['captured_at']!r} is not an ISO 8601 datetime"
            ) from exc
        # A time without zone is taken as UTC, the zone the mover's clock is set to.
        captured_at = captured_at.replace(tzinfo=UTC) if captured_at.tzinfo is None else captured_at
    sensor: dict = {}
    if fields.get("sensor", "").strip():
        try:
            sensor = json.loads(fields["sensor"])
        except json.JSONDecodeError as exc:
            raise ServiceError(422, f"sensor is not valid JSON: {exc}") from exc
        if not isinstance(sensor, dict):
            raise ServiceError(422, "sensor must be a JSON object")
    return kind, run_id, captured_at, sensor


def ingest_scan(
    ctx: ServiceContext,
    session: Session,
    segment: Segment,
    upload: ReceivedUpload,
    token: ApiToken,
) -> tuple[ScanUploadPublic, int | None]:
    """Validate and store an uploaded scan; maybe queue a comparison.

    Returns the answer and the id of a comparison to enqueue once committed. Nothing is
    stored when this raises. Runs in a worker thread (it reads the whole file).
    """
    assert upload.temp_path is not None
    kind, run_id, captured_at, sensor = _upload_metadata(upload.fields)
    try:
        suffix = check_suffix(upload.filename)
        if upload.size_bytes == 0:
            raise ScanFileError("the file is empty (0 bytes)")
        info = inspect_scan(upload.temp_path)
    except ScanFileError as exc:
        raise ServiceError(422, str(exc)) from exc

    duplicate = session.scalar(
        sa.select(Scan).where(Scan.segment_id == segment.id, Scan.sha256 == upload.sha256)
    )
    if duplicate is not None:
        answer = ScanUploadPublic(
            **scan_public(duplicate, segment).model_dump(),
            duplicate=True,
            became_reference=False,
            comparison_queued=False,
            comparison=None,
            note=f"this file is scan {duplicate.id} of the segment already; nothing was added",
        )
        return answer, None

    if kind == "auto":
        kind = "comparison" if segment.reference_scan_id is not None else "reference"
    stored = ctx.storage.put(upload.temp_path, "scans", suffix, upload.sha256)
    try:
        scan = Scan(
            segment_id=segment.id,
            kind=kind,
            sha256=stored.sha256,
            path=stored.path,
            format=info.format,
            size_bytes=stored.size_bytes,
            original_filename=upload.filename[:500],
            point_count=info.point_count,
            finite_point_count=info.finite_point_count,
            fields=info.fields,
            bbox_min=info.bbox_min,
            bbox_max=info.bbox_max,
            sensor=sensor,
            mover_run_id=run_id,
            captured_at=captured_at,
            uploaded_by_token_id=token.id,
        )
        session.add(scan)
        session.flush()
        became_reference = kind == "reference"
        if became_reference:
            segment.reference_scan_id = scan.id
        comparison = None
        note = ""
        if kind == "comparison":
            if segment.reference_scan_id is None:
                note = "the segment has no reference scan yet, so no comparison was queued"
            elif not ctx.settings.auto_compare:
                note = "automatic comparisons are off; POST .../comparisons to request one"
            else:
                comparison = new_comparison(
                    ctx, session, segment, scan, None, None, trigger="upload", token=token
                )
                ref = segment.reference_scan_id
                note = f"comparison {comparison.id} was queued against reference scan {ref}"
        session.commit()
    except BaseException:
        session.rollback()
        _drop_if_unreferenced(ctx, session, stored.path, stored.created)
        raise
    answer = ScanUploadPublic(
        **scan_public(scan, segment).model_dump(),
        duplicate=False,
        became_reference=became_reference,
        comparison_queued=comparison is not None,
        comparison=comparison_public(session, comparison) if comparison else None,
        note=note,
    )
    return answer, comparison.id if comparison else None


def _drop_if_unreferenced(ctx: ServiceContext, session: Session, path: str, created: bool) -> None:
    if not created:
        return
    try:
        if session.scalar(sa.select(Scan.id).where(Scan.path == path).limit(1)) is None:
            ctx.storage.remove(path)
    except Exception:  # the original error matters more; a stray file is harmless
        log.exception("could not check or remove %s after a failed upload", path)


# --- comparisons ------------------------------------------------------------------------


def pipeline_params(threshold_m: float | None, params: dict[str, Any] | None) -> dict[str, Any]:
    """Validated PipelineParams as stored JSON (defaults from the core, threshold applied)."""
    from tubewatch.compare.pipeline import PipelineParams

    try:
        validated = PipelineParams.model_validate(params or {})
    except ValidationError as exc:
        problems = "; ".join(
            f"{'.'.join(str(p) for p in e['loc']) or 'params'}: {e['msg']}" for e in exc.errors()
        )
        raise ServiceError(422, f"invalid pipeline parameters: {problems}") from exc
    if threshold_m is not None:
        validated = validated.with_threshold(threshold_m)
    return validated.model_dump(mode="json")


def new_comparison(
    ctx: ServiceContext,
    session: Session,
    segment: Segment,
    scan: Scan,
    threshold_m: float | None,
    params: dict[str, Any] | None,
    *,
    trigger: str,
    token: ApiToken,
    reference: Scan | None = None,
) -> Comparison:
    """A queued comparison row of ``scan`` against the segment's reference (not yet sent)."""
    if scan.segment_id != segment.id:
        raise ServiceError(
            422, f"scan {scan.id} belongs to segment {scan.segment_id}, not {segment.id}"
        )
    if reference is None:
        if segment.reference_scan_id is None:
            raise ServiceError(
                409, f"segment {segment.id} has no reference scan: upload one with kind=reference"
            )
        reference = get_or_404(session, Scan, segment.reference_scan_id)
    elif reference.segment_id != segment.id:
        raise ServiceError(
            422, f"scan {reference.id} belongs to segment {reference.segment_id}, not {segment.id}"
        )
    if threshold_m is None and not (params and "threshold_m" in params):
        threshold_m = ctx.settings.default_threshold_m
    stored = pipeline_params(threshold_m, params)
    comparison = Comparison(
        segment_id=segment.id,
        reference_scan_id=reference.id,
        scan_id=scan.id,
        status="queued",
        progress=0.0,
        stage="queued",
        threshold_m=float(stored["threshold_m"]),
        params=stored,
        trigger=trigger,
        attempts=0,
        requested_by_token_id=token.id,
    )
    session.add(comparison)
    session.flush()
    return comparison


def enqueue(ctx: ServiceContext, comparison_id: int) -> bool:
    """Send the job; a broker outage leaves it queued for the worker's start-up recovery."""
    try:
        send_comparison(ctx.celery, ctx.settings, comparison_id)
        return True
    except Exception:
        log.exception(
            "could not send comparison %s to the broker; it stays queued and a worker "
            "re-queues it when it starts",
            comparison_id,
        )
        return False


def comparison_public(session: Session, comparison: Comparison) -> ComparisonPublic:
    count = (
        session.scalar(sa.select(sa.func.count()).where(Anomaly.comparison_id == comparison.id))
        or 0
    )
    return ComparisonPublic.model_validate(comparison).model_copy(
        update={"anomaly_count": count, "tube": comparison.tube_summary}
    )


def artefact_of(session: Session, comparison: Comparison, name: str) -> Artefact:
    if comparison.status != "done":
        raise ServiceError(
            409,
            f"comparison {comparison.id} is {comparison.status}: "
            "its artefacts exist once it is done",
        )
    artefact = session.scalar(
        sa.select(Artefact).where(Artefact.comparison_id == comparison.id, Artefact.name == name)
    )
    if artefact is None:
        raise ServiceError(404, f"comparison {comparison.id} has no artefact named {name!r}")
    return artefact


def stored_path(ctx: ServiceContext, relative: str, what: str) -> Path:
    """The absolute path of a stored file; 404 when it has gone from the store."""
    path = ctx.storage.absolute(relative)
    if not path.is_file():
        raise ServiceError(404, f"the file of {what} is missing from the data directory")
    return path


# --- anomalies --------------------------------------------------------------------------


def review_anomaly(anomaly: Anomaly, review: AnomalyReview, token: ApiToken) -> None:
    anomaly.review_status = review.review_status
    anomaly.review_note = review.note
    anomaly.reviewed_by = token.name
    anomaly.reviewed_by_token_id = token.id
    anomaly.reviewed_at = utcnow()


def page(session: Session, query: sa.Select[Any], skip: int, limit: int) -> tuple[list[Any], int]:
    """One page of a query and the total count."""
    total = session.scalar(sa.select(sa.func.count()).select_from(query.order_by(None).subquery()))
    rows = list(session.scalars(query.offset(skip).limit(limit)))
    return rows, int(total or 0)
