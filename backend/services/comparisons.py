"""Comparison jobs: create the row with validated parameters, send it, say how it stands; their
artefacts and anomalies (an operator's review)."""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import sqlalchemy as sa
from sqlalchemy.orm import Session

from backend.core.broker import send_comparison
from backend.core.context import ServiceContext
from backend.core.db import get_or_404
from backend.core.errors import ServiceError
from backend.core.storage import StoredFileMissingError
from backend.models import Anomaly, ApiToken, Artefact, Comparison, Scan, Segment, utcnow
from backend.schemas import AnomalyPublic, AnomalyReview, ComparisonParams, ComparisonPublic

log = logging.getLogger(__name__)


def pipeline_params(threshold_m: float | None, params: ComparisonParams | None) -> dict[str, Any]:
    """The core's PipelineParams as stored JSON: its defaults, with what the client may set
    (``threshold_m``, the vehicle envelope) applied."""
    from tubewatch.compare.pipeline import PipelineParams
    from tubewatch.compare.tube import EnvelopeParams

    validated = PipelineParams()
    if threshold_m is None and params is not None:
        threshold_m = params.threshold_m
    if threshold_m is not None:
        validated = validated.with_threshold(threshold_m)
    envelope = params.tube.envelope if params and params.tube else None
    if envelope is not None:
        tube = validated.tube.model_copy(
            update={"envelope": EnvelopeParams(**envelope.model_dump())}
        )
        validated = validated.model_copy(update={"tube": tube})
    return validated.model_dump(mode="json")


def new_comparison(
    ctx: ServiceContext,
    session: Session,
    segment: Segment,
    scan: Scan,
    threshold_m: float | None,
    params: ComparisonParams | None,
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
    if threshold_m is None and not (params and params.threshold_m is not None):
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
        update={
            "anomaly_count": count,
            "tube": comparison.tube_summary,
            "scan_tube": comparison.scan_tube_summary,
        }
    )


def anomalies_of(session: Session, comparison_id: int) -> list[AnomalyPublic]:
    """Every anomaly of a comparison, by the core's index."""
    rows = session.scalars(
        sa.select(Anomaly).where(Anomaly.comparison_id == comparison_id).order_by(Anomaly.index)
    )
    return [AnomalyPublic.model_validate(a) for a in rows]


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


def missing(what: str) -> ServiceError:
    """The answer when a stored file named in the database has gone from the store."""
    return ServiceError(404, f"the file of {what} is missing from the store")


@contextlib.contextmanager
def stored_copy(ctx: ServiceContext, relative: str, what: str) -> Iterator[Path]:
    """A local file holding a stored file, for a reader, valid in the ``with`` block (the file
    itself for the local store, a cached download for S3); 404 when it has gone."""
    try:
        with ctx.storage.local_copy(relative) as path:
            yield path
    except StoredFileMissingError as exc:
        raise missing(what) from exc


def review_anomaly(anomaly: Anomaly, review: AnomalyReview, token: ApiToken) -> None:
    anomaly.review_status = review.review_status
    anomaly.review_note = review.note
    anomaly.reviewed_by = token.name
    anomaly.reviewed_by_token_id = token.id
    anomaly.reviewed_at = utcnow()
