"""The comparison job: claim the row, run the core pipeline, store everything in one go.

The job table is the source of truth. A run first *claims* its row with one atomic UPDATE
(queued, or running with a stale heartbeat); a second delivery of the same message finds the
row claimed or done and does nothing. Results are written in one transaction that also checks
the claim is still ours, and anomalies are unique per (comparison, index): however often the
task runs, a comparison has one set of anomalies.
"""

from __future__ import annotations

import contextvars
import errno
import logging
import os
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import timedelta
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import numpy as np
import sqlalchemy as sa

from backend.alarms.rules import on_comparison_done, on_comparison_failed
from backend.core.context import ServiceContext
from backend.core.storage import StorageUnavailableError, StoredFileMissingError, sha256_of
from backend.models import Anomaly, Artefact, Comparison, Scan, Segment, utcnow
from backend.services.chainage import file_to_tube_m
from backend.services.history import track_comparison
from tubewatch.io.decision import DecisionArtefact
from tubewatch.scan.geometry import ScannerGeometry

if TYPE_CHECKING:  # the pipeline is imported when a job runs, not when the worker starts
    from tubewatch.compare.pipeline import ComparisonResult, PipelineParams
    from tubewatch.scan.types import PointCloud

log = logging.getLogger(__name__)

# Loading takes the first slice of progress, storing the last; the core's own fraction between.
LOAD_END, PIPELINE_END = 0.05, 0.9
MAX_ATTEMPTS = 5


class TransientError(Exception):
    """The database, broker or store is unreachable for now; the task should be retried."""


TRANSIENT = (
    sa.exc.OperationalError,
    sa.exc.InterfaceError,
    sa.exc.TimeoutError,
    StorageUnavailableError,
)


def rows_matched(result: sa.Result[Any]) -> int:
    """How many rows an UPDATE matched. Session.execute is typed as returning a Result; for an
    UPDATE it is a CursorResult, which holds the count."""
    return cast("sa.CursorResult[Any]", result).rowcount


@dataclass(frozen=True)
class Outcome:
    status: str  # done | failed | skipped
    detail: str = ""
    messages: tuple[int, ...] = ()
    """Webhook outbox rows written with the result, for the task to send."""


def owner_name() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


def claim(ctx: ServiceContext, comparison_id: int, owner: str, *, force: bool = False) -> str:
    """Take the job: ``"claimed"``, or the status that made another run own it."""
    now = utcnow()
    stale = now - timedelta(seconds=ctx.settings.stale_after_s)
    claimable = sa.or_(
        Comparison.status == "queued",
        sa.and_(
            Comparison.status == "running",
            sa.or_(Comparison.heartbeat_at.is_(None), Comparison.heartbeat_at < stale),
        ),
    )
    if force:
        claimable = sa.or_(claimable, Comparison.status.in_(("done", "failed")))
    with ctx.sessions.begin() as session:
        result = session.execute(
            sa.update(Comparison)
            .where(Comparison.id == comparison_id, claimable)
            .values(
                status="running",
                owner=owner,
                heartbeat_at=now,
                started_at=now,
                finished_at=None,
                attempts=Comparison.attempts + 1,
                progress=0.0,
                stage="starting",
                error=None,
            )
            .execution_options(synchronize_session=False)
        )
        if rows_matched(result) == 1:
            return "claimed"
        status = session.scalar(sa.select(Comparison.status).where(Comparison.id == comparison_id))
    return status or "missing"


class _Heartbeat:
    """Refreshes the job's heartbeat while it runs, so recovery knows its owner is alive."""

    def __init__(self, ctx: ServiceContext, comparison_id: int, owner: str) -> None:
        self.ctx, self.comparison_id, self.owner = ctx, comparison_id, owner
        self._stop = threading.Event()
        # The thread's log lines carry the job's ids too (a thread does not inherit them).
        context = contextvars.copy_context()
        self._thread = threading.Thread(
            target=context.run, args=(self._run,), name="job-heartbeat", daemon=True
        )

    def __enter__(self) -> _Heartbeat:
        self._thread.start()
        return self

    def __exit__(self, *_: object) -> None:
        self._stop.set()
        self._thread.join(timeout=5)

    def _run(self) -> None:
        while not self._stop.wait(self.ctx.settings.heartbeat_interval_s):
            try:
                with self.ctx.sessions.begin() as session:
                    session.execute(
                        sa.update(Comparison)
                        .where(Comparison.id == self.comparison_id, Comparison.owner == self.owner)
                        .values(heartbeat_at=utcnow())
                    )
            except Exception:  # a missed beat is not fatal; a long outage makes it stale
                log.warning("heartbeat of comparison %s failed", self.comparison_id, exc_info=True)


def progress_writer(
    ctx: ServiceContext, comparison_id: int, owner: str, min_interval_s: float = 0.5
) -> Callable[[float, str], None]:
    """An ``on_progress`` that updates the job row (throttled; stage changes always written)."""
    last_time = [0.0]
    last_stage = [""]

    def on_progress(fraction: float, stage: str) -> None:
        now = time.monotonic()
        if stage == last_stage[0] and now - last_time[0] < min_interval_s:
            return
        last_time[0], last_stage[0] = now, stage
        try:
            with ctx.sessions.begin() as session:
                session.execute(
                    sa.update(Comparison)
                    .where(Comparison.id == comparison_id, Comparison.owner == owner)
                    .values(
                        progress=float(min(max(fraction, 0.0), 1.0)),
                        stage=stage[:64],
                        heartbeat_at=utcnow(),
                    )
                )
        except TRANSIENT:
            log.warning("progress of comparison %s not written", comparison_id, exc_info=True)

    return on_progress


def _load_scan(ctx: ServiceContext, scan_id: int, path: str, sha256: str) -> PointCloud:
    from tubewatch.io import read_point_cloud

    try:
        # A local file for the reader: the stored file itself, or a download from S3.
        with ctx.storage.local_copy(path) as local:
            if sha256_of(local) != sha256:
                raise ValueError(
                    f"the stored file of scan {scan_id} no longer matches its sha256 "
                    "(corrupted or replaced in the store); upload the scan again"
                )
            return read_point_cloud(local)
    except StoredFileMissingError as exc:
        raise FileNotFoundError(
            f"the file of scan {scan_id} is missing from the store ({path})"
        ) from exc


def _given(stored: dict[str, Any] | None) -> ScannerGeometry | None:
    """A scan's stored geometry when a mover, a run header or a bag gave it."""
    if stored is None or stored.get("source") != "given":
        return None
    return ScannerGeometry.model_validate(stored)


def _dumped(geometry: ScannerGeometry | None) -> dict[str, Any] | None:
    return None if geometry is None else _finite_or_none(geometry.model_dump(mode="json"))


def _decision_artefact(result: ComparisonResult) -> DecisionArtefact:
    """Per point, changed or not and the tolerance it was held to (the pictures' measures)."""
    changes = result.changes
    return DecisionArtefact(
        reference_changed=changes.reference.changed,
        comparison_changed=changes.comparison.changed,
        reference_lod_m=changes.reference.lod_m,
        comparison_lod_m=changes.comparison.lod_m,
    )


def _scan_tube_summary(result: ComparisonResult, params: PipelineParams) -> dict[str, Any]:
    """The tube as the comparison scan saw it (the core measures the reference's): the same
    analysis on the aligned comparison, so the geometry can be followed run by run."""
    from tubewatch.compare.tube import analyse_tube

    profile = analyse_tube(
        result.aligned_comparison.points,
        params.tube,
        chainage_origin_m=float(result.reference_origin[0]),
    )
    summary = profile.summary()
    summary["min_clearance_m"] = result.tube.min_clearance_m
    return dict(_finite_or_none(summary))


def _write_json(path: Path, data: Any) -> None:
    import json

    path.write_text(json.dumps(data, allow_nan=False, indent=1))


def _finite_or_none(value: Any) -> Any:
    """JSON has no NaN: replace non-finite floats, recursively."""
    if isinstance(value, float):
        return value if np.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite_or_none(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite_or_none(v) for v in value]
    return value


def run_comparison(ctx: ServiceContext, comparison_id: int, *, force: bool = False) -> Outcome:
    """Run one comparison job to done or failed (or skip it when another run owns it).

    Raises :class:`TransientError` when the database is unreachable; the job is then left
    (or put back) queued for a retry.
    """
    owner = owner_name()
    try:
        claimed = claim(ctx, comparison_id, owner, force=force)
    except TRANSIENT as exc:
        raise TransientError(f"could not claim comparison {comparison_id}: {exc}") from exc
    if claimed != "claimed":
        log.info("comparison %s skipped: it is %s", comparison_id, claimed)
        return Outcome("skipped", claimed)

    try:
        with _Heartbeat(ctx, comparison_id, owner):
            return _run_claimed(ctx, comparison_id, owner)
    except TRANSIENT as exc:
        _release(ctx, comparison_id, owner)
        raise TransientError(f"comparison {comparison_id}: {exc}") from exc


def _run_claimed(ctx: ServiceContext, comparison_id: int, owner: str) -> Outcome:
    from tubewatch.compare.pipeline import PipelineParams, compare

    with ctx.sessions() as session:
        job = session.get(Comparison, comparison_id)
        assert job is not None
        if job.attempts > MAX_ATTEMPTS:
            reason = f"gave up after {job.attempts - 1} attempts that did not finish"
            return _fail(ctx, comparison_id, owner, reason)
        segment = session.get(Segment, job.segment_id)
        reference = session.get(Scan, job.reference_scan_id)
        scan = session.get(Scan, job.scan_id)
        assert segment is not None and reference is not None and scan is not None
        params_json = dict(job.params)
        ref_file = (reference.id, reference.path, reference.sha256)
        cmp_file = (scan.id, scan.path, scan.sha256)
        stored_geometry = {"reference": reference.geometry, "comparison": scan.geometry}
        ref_geometry, cmp_geometry = _given(reference.geometry), _given(scan.geometry)
        to_tube_m = file_to_tube_m(
            segment.chainage_start_m,
            segment.chainage_end_m,
            (reference.bbox_min[0], reference.bbox_max[0]),
        )
        session.expunge(segment)

    on_progress = progress_writer(ctx, comparison_id, owner)
    try:
        on_progress(0.0, "load")
        # Parameters queued by an earlier version may name fields removed since: dropped
        # (and the parameters actually used stored with the result) instead of failing.
        params, dropped = PipelineParams.from_stored(params_json)
        if dropped:
            log.warning(
                "comparison %s: stored parameters no longer used, dropped: %s",
                comparison_id,
                ", ".join(dropped),
            )
        ref_cloud = _load_scan(ctx, *ref_file)
        cmp_cloud = _load_scan(ctx, *cmp_file)
        on_progress(LOAD_END, "register")
        # Each scan's own geometry (the scans may come from different movers); None lets the
        # core take the file's VIEWPOINT or estimate it.
        result = compare(
            ref_cloud,
            cmp_cloud,
            params,
            reference_geometry=ref_geometry,
            comparison_geometry=cmp_geometry,
            on_progress=lambda f, s: on_progress(LOAD_END + (PIPELINE_END - LOAD_END) * f, s),
        )
        on_progress(PIPELINE_END, "store")
        artefact = result.viewer_artefact(segment.chainage_start_m)
        viewer = ctx.storage.write("artefacts", ".npz", artefact.write)
        decision = ctx.storage.write("artefacts", ".npz", _decision_artefact(result).write)
        tube_json = _finite_or_none(result.tube.to_json_dict())
        tube_file = ctx.storage.write("artefacts", ".json", lambda p: _write_json(p, tube_json))
        scan_tube = _scan_tube_summary(result, params)
    except TRANSIENT:
        raise
    except Exception as exc:  # bad data or a failing pipeline: the job fails with the reason
        log.warning("comparison %s failed", comparison_id, exc_info=True)
        return _fail(ctx, comparison_id, owner, _reason(exc, ctx.settings.task_time_limit_s))

    anomalies = [
        Anomaly(
            comparison_id=comparison_id,
            segment_id=segment.id,
            index=int(a.id),
            kind=a.kind,
            centroid=[float(v) for v in a.centroid],
            bbox_min=[float(v) for v in a.bbox_min],
            bbox_max=[float(v) for v in a.bbox_max],
            local_chainage_m=float(a.chainage_m),
            chainage_m=to_tube_m + float(a.chainage_m),
            max_deviation_m=float(a.max_deviation_m),
            mean_deviation_m=float(a.mean_deviation_m),
            n_points=int(a.n_points),
            n_points_comparison=int(a.n_points_comparison),
            n_points_reference=int(a.n_points_reference),
            displacement_m=[float(v) for v in a.displacement_m] if a.displacement_m else None,
            notes=list(a.notes),
            severity=str(a.severity),
            in_envelope=bool(a.in_envelope),
        )
        for a in result.anomalies
    ]
    octet = "application/octet-stream"
    stored_files = (
        ("viewer", viewer, octet),
        ("decision", decision, octet),
        ("tube", tube_file, "application/json"),
    )
    artefacts = [
        Artefact(
            comparison_id=comparison_id,
            name=name,
            path=stored.path,
            sha256=stored.sha256,
            size_bytes=stored.size_bytes,
            media_type=media_type,
        )
        for name, stored, media_type in stored_files
    ]
    with ctx.sessions.begin() as session:
        mine = session.execute(
            sa.update(Comparison)
            .where(
                Comparison.id == comparison_id,
                Comparison.owner == owner,
                Comparison.status == "running",
            )
            .values(
                status="done",
                progress=1.0,
                stage="done",
                params=params.model_dump(mode="json"),
                registration=_finite_or_none(result.registration.to_json_dict()),
                timings_s=_finite_or_none(dict(result.timings_s)),
                tube_summary=tube_json["summary"],
                scan_tube_summary=scan_tube,
                geometry={
                    "stored": stored_geometry,
                    "used": {
                        "reference": _dumped(result.reference_geometry),
                        "comparison": _dumped(result.comparison_geometry),
                    },
                },
                finished_at=utcnow(),
                heartbeat_at=utcnow(),
                error=None,
            )
        )
        if rows_matched(mine) != 1:
            # Another run took the job over (our heartbeat went stale); its results count.
            session.rollback()
            log.warning("comparison %s: claim lost before storing, results dropped", comparison_id)
            return Outcome("skipped", "claim lost")
        session.execute(sa.delete(Anomaly).where(Anomaly.comparison_id == comparison_id))
        session.execute(sa.delete(Artefact).where(Artefact.comparison_id == comparison_id))
        session.add_all([*anomalies, *artefacts])
        track_comparison(session, comparison_id)  # the same objects in earlier runs
        # The alarm and its webhook outbox rows commit with the result, or not at all.
        messages = on_comparison_done(session, comparison_id, anomalies, ctx.settings.public_url)
    log.info("comparison %s done: %d anomalies", comparison_id, len(anomalies))
    return Outcome("done", f"{len(anomalies)} anomalies", tuple(messages))


def over_budget_reason(budget_s: float) -> str:
    return f"stopped: the comparison ran past its time budget of {budget_s:g} s"


def _reason(exc: BaseException, budget_s: float) -> str:
    from celery.exceptions import SoftTimeLimitExceeded

    if isinstance(exc, SoftTimeLimitExceeded):
        return over_budget_reason(budget_s)
    if isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT):
        return "the data directory is full: the comparison's results could not be written"
    text = str(exc).strip() or repr(exc)
    if isinstance(exc, (ValueError, FileNotFoundError)):
        return text[:4000]
    return f"{type(exc).__name__}: {text}"[:4000]


def _fail(ctx: ServiceContext, comparison_id: int, owner: str, reason: str) -> Outcome:
    messages: list[int] = []
    with ctx.sessions.begin() as session:
        failed = session.execute(
            sa.update(Comparison)
            .where(Comparison.id == comparison_id, Comparison.owner == owner)
            .values(status="failed", stage="failed", error=reason, finished_at=utcnow())
        )
        if rows_matched(failed) == 1:
            messages = on_comparison_failed(session, comparison_id, reason, ctx.settings.public_url)
    return Outcome("failed", reason, tuple(messages))


def _release(ctx: ServiceContext, comparison_id: int, owner: str) -> None:
    """Best effort: put a job back to queued after a transient error (else it goes stale)."""
    try:
        with ctx.sessions.begin() as session:
            session.execute(
                sa.update(Comparison)
                .where(Comparison.id == comparison_id, Comparison.owner == owner)
                .values(status="queued", stage="retrying", owner=None)
            )
    except Exception:
        log.warning("could not release comparison %s", comparison_id, exc_info=True)


def mark_failed(ctx: ServiceContext, comparison_id: int, reason: str) -> None:
    """Fail a job whatever its owner (after the last retry); best effort."""
    try:
        with ctx.sessions.begin() as session:
            failed = session.execute(
                sa.update(Comparison)
                .where(Comparison.id == comparison_id, Comparison.status.in_(("queued", "running")))
                .values(status="failed", stage="failed", error=reason, finished_at=utcnow())
            )
            if rows_matched(failed) == 1:
                # Sent by the webhook sweep (this path has no task to hand them to).
                on_comparison_failed(session, comparison_id, reason, ctx.settings.public_url)
    except Exception:
        log.warning("could not mark comparison %s failed", comparison_id, exc_info=True)
