"""Adding a scan to a segment, whatever brought it: an upload, a streamed run, a bag.

:func:`add_scan` takes a file already checked (its :class:`ScanFileInfo`) and typed metadata:
it refuses nothing the callers have not refused already, stores the file content-addressed,
makes the first scan of a segment its reference and queues a comparison for a later one.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any, Literal

import numpy as np
import sqlalchemy as sa
from sqlalchemy.orm import Session

from backend.core.context import ServiceContext
from backend.core.errors import ServiceError
from backend.models import ApiToken, Comparison, Scan, Segment
from backend.schemas import ScanPublic, ScanUploadPublic
from backend.services.comparisons import comparison_public, new_comparison
from backend.services.history import change_reference
from backend.services.scanfiles import ScanFileInfo
from tubewatch.scan.geometry import ScannerGeometry

log = logging.getLogger(__name__)

UploadKind = Literal["reference", "comparison", "auto"]
"""``auto``: the reference when the segment has none yet, else a comparison."""


@dataclass(frozen=True)
class ScanFile:
    """A checked scan file waiting in the store's tmp folder (moved into the store on success)."""

    temp_path: Path
    filename: str
    sha256: str
    size_bytes: int
    info: ScanFileInfo


@dataclass(frozen=True)
class ScanMeta:
    """What is known about a scan besides its points."""

    kind: UploadKind = "auto"
    mover_run_id: str | None = None
    captured_at: datetime | None = None
    sensor: dict[str, Any] = field(default_factory=dict)
    """Free-form description of the sensor, as the mover or the uploader gave it."""
    mover_id: int | None = None
    geometry: ScannerGeometry | None = None
    """Given by a mover record, a run header or a bag; None: the file's VIEWPOINT, if it has
    one, else nothing (the core estimates it)."""


@dataclass(frozen=True)
class AddedScan:
    """The answer for the caller, and the comparison to send once the session is committed."""

    answer: ScanUploadPublic
    comparison_id: int | None


def scan_public(scan: Scan, segment: Segment) -> ScanPublic:
    return ScanPublic.model_validate(scan).model_copy(
        update={"is_reference": segment.reference_scan_id == scan.id}
    )


def add_scan(
    ctx: ServiceContext,
    session: Session,
    segment: Segment,
    file: ScanFile,
    meta: ScanMeta,
    token: ApiToken,
) -> AddedScan:
    """Store a scan of ``segment`` and commit; maybe queue (not send) its comparison.

    The same file twice in a segment is one scan (the answer says ``duplicate``). Nothing is
    stored when this raises.
    """
    duplicate = session.scalar(
        sa.select(Scan).where(Scan.segment_id == segment.id, Scan.sha256 == file.sha256)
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
        return AddedScan(answer, None)

    kind = meta.kind
    if kind == "reference" and segment.reference_scan_id is not None and token.role != "admin":
        # A changed state must not silently become the baseline: replacing it is an admin's
        # decision, as PUT /segments/{id}/reference is.
        raise ServiceError(
            409,
            f"segment {segment.id} has a reference scan ({segment.reference_scan_id}) already; "
            f"a {token.role} token may not replace it: upload with kind=comparison (or auto), "
            f"or ask an admin to change it with PUT /api/v1/segments/{segment.id}/reference",
            problem="reference-exists",
        )
    if kind == "auto":
        kind = "comparison" if segment.reference_scan_id is not None else "reference"
    suffix = "." + file.info.format
    stored = ctx.storage.put(file.temp_path, "scans", suffix, file.sha256)
    info = file.info
    geometry = meta.geometry
    if geometry is None and info.viewpoint is not None:
        geometry = ScannerGeometry.from_viewpoint(np.asarray(info.viewpoint))
    comparison: Comparison | None = None
    try:
        scan = Scan(
            segment_id=segment.id,
            kind=kind,
            sha256=stored.sha256,
            path=stored.path,
            format=info.format,
            size_bytes=stored.size_bytes,
            original_filename=file.filename[:500],
            point_count=info.point_count,
            finite_point_count=info.finite_point_count,
            fields=info.fields,
            bbox_min=info.bbox_min,
            bbox_max=info.bbox_max,
            sensor=meta.sensor,
            mover_run_id=meta.mover_run_id,
            mover_id=meta.mover_id,
            geometry=None if geometry is None else geometry.model_dump(mode="json"),
            captured_at=meta.captured_at,
            uploaded_by_token_id=token.id,
        )
        session.add(scan)
        session.flush()
        became_reference = kind == "reference"
        if became_reference:
            why = (
                "the segment's first scan"
                if segment.reference_scan_id is None
                else f"uploaded as kind=reference ({file.filename[:200]})"
            )
            change_reference(session, segment, scan, reason=why, token=token)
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
    return AddedScan(answer, comparison.id if comparison else None)


def _drop_if_unreferenced(ctx: ServiceContext, session: Session, path: str, created: bool) -> None:
    if not created:
        return
    try:
        if session.scalar(sa.select(Scan.id).where(Scan.path == path).limit(1)) is None:
            ctx.storage.remove(path)
    except Exception:  # the original error matters more; a stray file is harmless
        log.exception("could not check or remove %s after a failed upload", path)
