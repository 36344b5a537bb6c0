"""A segment's history: the same object followed run to run, the tube's geometry over time,
re-baselining, and the whole tube at a glance.

Tracking. Each finished comparison's anomalies are matched with the tracks still open for the
same reference: an anomaly whose centroid lies within ``match_radius`` of a track's latest
sighting continues it (nearest pairs first, one to one). A continued track is ``growing`` when
its size or its deviation grew by more than ``GROW_FRACTION`` (and at least the ``GROW_MIN``
amounts) since the previous run, else ``persisting``; an anomaly matching no track starts a
``new`` one; an open track that no anomaly continues is ``gone``. Runs are taken in the order
of their scans, one comparison per scan (the latest): a comparison finishing out of that order,
or run again, rebuilds the tracks of its reference from its runs, so the result does not
depend on the order in which workers finish. When the reference changes, open tracks become
``accepted``: the new reference holds them.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime
from typing import Any

import sqlalchemy as sa
from sqlalchemy.orm import Session

from backend.alarms.models import Alarm
from backend.core.errors import ServiceError
from backend.models import (
    Anomaly,
    AnomalyTrack,
    ApiToken,
    Comparison,
    ReferenceChange,
    Scan,
    Segment,
    Tube,
    utcnow,
)
from backend.schemas import (
    AnomalyPublic,
    AnomalyTrackHistoryPublic,
    AnomalyTrackPublic,
    GeometryPointPublic,
    LastRunPublic,
    SegmentOverviewPublic,
    TrackEventPublic,
    TubeOverviewPublic,
)
from backend.services.comparisons import comparison_public
from backend.services.tubes import segment_public, tube_public

MATCH_RADIUS_M = 0.30
"""Least distance between centroids of two sightings of one object (registration and the
grouping move a centroid by centimetres; half the object's size is added for large ones)."""
GROW_FRACTION = 0.20
GROW_MIN_SIZE_M = 0.02
GROW_MIN_DEVIATION_M = 0.005
TREND_RUNS = 8
"""Comparisons shown in a segment's anomaly-count trend."""


# --- tracking ---------------------------------------------------------------------------


def anomaly_extent_m(anomaly: Anomaly) -> float:
    """The largest extent of an anomaly's bounding box, metres."""
    return max(hi - lo for lo, hi in zip(anomaly.bbox_min, anomaly.bbox_max, strict=True))


def match_radius_m(a: Anomaly, track: AnomalyTrack) -> float:
    return max(MATCH_RADIUS_M, 0.5 * max(anomaly_extent_m(a), track.size_m))


def _distance(a: Sequence[float], b: Sequence[float]) -> float:
    return math.dist([float(v) for v in a], [float(v) for v in b])


def _grew(a: Anomaly, track: AnomalyTrack) -> bool:
    size, deviation = anomaly_extent_m(a), a.max_deviation_m
    size_step = max(GROW_FRACTION * track.size_m, GROW_MIN_SIZE_M)
    deviation_step = max(GROW_FRACTION * track.max_deviation_m, GROW_MIN_DEVIATION_M)
    return size - track.size_m > size_step or deviation - track.max_deviation_m > deviation_step


def measured_at(comparison: Comparison, scan: Scan | None) -> datetime:
    """When a run measured the tube: its scan's capture time, else its upload, else the
    comparison's end."""
    if scan is not None:
        return scan.captured_at or scan.uploaded_at
    return comparison.finished_at or comparison.created_at


def _epoch_runs(session: Session, segment_id: int, reference_scan_id: int) -> list[Comparison]:
    """The finished comparisons against one reference, one per scan (the latest), by scan."""
    rows = session.scalars(
        sa.select(Comparison)
        .where(
            Comparison.segment_id == segment_id,
            Comparison.reference_scan_id == reference_scan_id,
            Comparison.status == "done",
        )
        .order_by(Comparison.scan_id, Comparison.id)
    ).all()
    latest: dict[int, Comparison] = {}
    for c in rows:
        latest[c.scan_id] = c
    return [latest[k] for k in sorted(latest)]


def _advance(session: Session, comparison: Comparison, when: datetime) -> None:
    """Match one run's anomalies with the open tracks of its reference (see the module)."""
    anomalies = list(
        session.scalars(
            sa.select(Anomaly).where(Anomaly.comparison_id == comparison.id).order_by(Anomaly.index)
        )
    )
    open_tracks = list(
        session.scalars(
            sa.select(AnomalyTrack)
            .where(
                AnomalyTrack.segment_id == comparison.segment_id,
                AnomalyTrack.reference_scan_id == comparison.reference_scan_id,
                AnomalyTrack.status == "open",
            )
            .order_by(AnomalyTrack.id)
        )
    )
    pairs = sorted(
        (d, i, j)
        for i, a in enumerate(anomalies)
        for j, t in enumerate(open_tracks)
        if (d := _distance(a.centroid, t.centroid)) <= match_radius_m(a, t)
    )
    taken_a: dict[int, int] = {}
    taken_t: set[int] = set()
    for _, i, j in pairs:
        if i not in taken_a and j not in taken_t:
            taken_a[i] = j
            taken_t.add(j)
    for i, a in enumerate(anomalies):
        if i in taken_a:
            track = open_tracks[taken_a[i]]
            a.track_state = "growing" if _grew(a, track) else "persisting"
            track.occurrences += 1
        else:
            track = AnomalyTrack(
                segment_id=comparison.segment_id,
                reference_scan_id=comparison.reference_scan_id,
                status="open",
                peak_deviation_m=0.0,
                occurrences=1,
                first_comparison_id=comparison.id,
                first_seen_at=when,
            )
            session.add(track)
            a.track_state = "new"
        track.kind = a.kind
        track.chainage_m = a.chainage_m
        track.centroid = [float(v) for v in a.centroid]
        track.size_m = anomaly_extent_m(a)
        track.max_deviation_m = a.max_deviation_m
        track.peak_deviation_m = max(track.peak_deviation_m, a.max_deviation_m)
        track.last_comparison_id = comparison.id
        track.last_seen_at = when
        session.flush()
        a.track_id = track.id
    for j, track in enumerate(open_tracks):
        if j not in taken_t:
            track.status = "gone"
            track.ended_comparison_id = comparison.id
            track.ended_at = when
    session.flush()


def _rebuild(session: Session, segment_id: int, reference_scan_id: int) -> None:
    """The tracks of one reference again from all its runs, in scan order."""
    old = sa.select(AnomalyTrack.id).where(
        AnomalyTrack.segment_id == segment_id,
        AnomalyTrack.reference_scan_id == reference_scan_id,
    )
    session.execute(
        sa.update(Anomaly)
        .where(Anomaly.track_id.in_(old))
        .values(track_id=None, track_state=None)
        .execution_options(synchronize_session=False)
    )
    session.execute(
        sa.delete(AnomalyTrack)
        .where(
            AnomalyTrack.segment_id == segment_id,
            AnomalyTrack.reference_scan_id == reference_scan_id,
        )
        .execution_options(synchronize_session=False)
    )
    session.expire_all()
    for run in _epoch_runs(session, segment_id, reference_scan_id):
        _advance(session, run, measured_at(run, session.get(Scan, run.scan_id)))
    segment = session.get(Segment, segment_id)
    if segment is not None and segment.reference_scan_id != reference_scan_id:
        change = session.scalar(
            sa.select(ReferenceChange)
            .where(
                ReferenceChange.segment_id == segment_id,
                ReferenceChange.previous_scan_id == reference_scan_id,
            )
            .order_by(ReferenceChange.id.desc())
            .limit(1)
        )
        _accept_open(session, segment_id, reference_scan_id, change)


def track_comparison(session: Session, comparison_id: int) -> None:
    """Follow a finished comparison's anomalies into the segment's tracks (in its transaction).

    Incremental when the comparison is the newest run of its reference; otherwise (a run
    finishing out of order, a comparison run again) the reference's tracks are rebuilt.
    """
    comparison = session.get(Comparison, comparison_id)
    if comparison is None or comparison.status != "done":
        return
    # One tracker per segment at a time (PostgreSQL; SQLite writes one at a time anyway): a
    # second worker's run waits here, then sees the first's tracks.
    session.execute(
        sa.select(Segment.id).where(Segment.id == comparison.segment_id).with_for_update()
    )
    runs = _epoch_runs(session, comparison.segment_id, comparison.reference_scan_id)
    if not runs or runs[-1].id != comparison.id:
        # A newer run exists, or a later comparison of this scan replaced this one.
        _rebuild(session, comparison.segment_id, comparison.reference_scan_id)
        return
    seen_before = session.scalar(
        sa.select(sa.func.count())
        .select_from(AnomalyTrack)
        .where(
            AnomalyTrack.segment_id == comparison.segment_id,
            sa.or_(
                AnomalyTrack.first_comparison_id == comparison.id,
                AnomalyTrack.last_comparison_id == comparison.id,
                AnomalyTrack.ended_comparison_id == comparison.id,
            ),
        )
    )
    tracked_ids = {
        row
        for row in session.scalars(
            sa.select(AnomalyTrack.last_comparison_id).where(
                AnomalyTrack.segment_id == comparison.segment_id,
                AnomalyTrack.reference_scan_id == comparison.reference_scan_id,
            )
        )
        if row is not None
    } | {
        row
        for row in session.scalars(
            sa.select(AnomalyTrack.ended_comparison_id).where(
                AnomalyTrack.segment_id == comparison.segment_id,
                AnomalyTrack.reference_scan_id == comparison.reference_scan_id,
            )
        )
        if row is not None
    }
    previous = {r.id for r in runs[:-1]}
    if seen_before or not tracked_ids <= previous:
        _rebuild(session, comparison.segment_id, comparison.reference_scan_id)
        return
    _advance(session, comparison, measured_at(comparison, session.get(Scan, comparison.scan_id)))


# --- re-baselining ----------------------------------------------------------------------


def _accept_open(
    session: Session, segment_id: int, reference_scan_id: int, change: ReferenceChange | None
) -> None:
    now = change.changed_at if change is not None else utcnow()
    session.execute(
        sa.update(AnomalyTrack)
        .where(
            AnomalyTrack.segment_id == segment_id,
            AnomalyTrack.reference_scan_id == reference_scan_id,
            AnomalyTrack.status == "open",
        )
        .values(
            status="accepted",
            reference_change_id=change.id if change is not None else None,
            ended_at=now,
        )
        .execution_options(synchronize_session=False)
    )
    session.expire_all()


def change_reference(
    session: Session,
    segment: Segment,
    scan: Scan,
    *,
    reason: str,
    token: ApiToken | None,
    comparison: Comparison | None = None,
) -> ReferenceChange:
    """Make ``scan`` the segment's reference and put the change on record (not committed).

    The previous reference stays stored, and the tracks open against it become accepted.
    """
    if scan.segment_id != segment.id:
        raise ServiceError(
            422, f"scan {scan.id} belongs to segment {scan.segment_id}, not {segment.id}"
        )
    previous = segment.reference_scan_id
    change = ReferenceChange(
        segment_id=segment.id,
        previous_scan_id=previous,
        scan_id=scan.id,
        comparison_id=comparison.id if comparison is not None else None,
        reason=reason.strip(),
        changed_by=token.name if token is not None else "",
        changed_by_token_id=token.id if token is not None else None,
        changed_at=utcnow(),
    )
    session.add(change)
    segment.reference_scan_id = scan.id
    session.flush()
    if previous is not None and previous != scan.id:
        _accept_open(session, segment.id, previous, change)
    return change


def rebaseline(
    session: Session, segment: Segment, comparison: Comparison, reason: str, token: ApiToken
) -> ReferenceChange:
    """Accept a finished comparison of ``segment`` as its new reference, with a reason."""
    if comparison.segment_id != segment.id:
        raise ServiceError(
            422,
            f"comparison {comparison.id} belongs to segment {comparison.segment_id}, "
            f"not {segment.id}",
        )
    if comparison.status != "done":
        raise ServiceError(
            409,
            f"comparison {comparison.id} is {comparison.status}: only a finished comparison "
            "can be accepted as the reference",
        )
    if segment.reference_scan_id == comparison.scan_id:
        raise ServiceError(
            409, f"scan {comparison.scan_id} is the reference of segment {segment.id} already"
        )
    scan = session.get(Scan, comparison.scan_id)
    if scan is None:
        raise ServiceError(404, f"the scan of comparison {comparison.id} has gone")
    return change_reference(
        session, segment, scan, reason=reason, token=token, comparison=comparison
    )


# --- what the API shows -----------------------------------------------------------------


def _latest_state(session: Session, track: AnomalyTrack) -> str | None:
    return session.scalar(
        sa.select(Anomaly.track_state)
        .where(Anomaly.track_id == track.id)
        .order_by(Anomaly.comparison_id.desc())
        .limit(1)
    )


def track_public(session: Session, track: AnomalyTrack) -> AnomalyTrackPublic:
    return AnomalyTrackPublic.model_validate(track).model_copy(
        update={"latest_state": _latest_state(session, track)}
    )


def track_history(session: Session, track: AnomalyTrack) -> AnomalyTrackHistoryPublic:
    """A track and its timeline: each run that showed it, then how it ended."""
    rows = session.execute(
        sa.select(Anomaly, Comparison, Scan)
        .join(Comparison, Comparison.id == Anomaly.comparison_id)
        .outerjoin(Scan, Scan.id == Comparison.scan_id)
        .where(Anomaly.track_id == track.id)
        .order_by(Comparison.scan_id, Comparison.id)
    ).all()
    timeline = [
        TrackEventPublic(
            state=a.track_state or "persisting",
            comparison_id=c.id,
            scan_id=c.scan_id,
            measured_at=measured_at(c, s),
            anomaly=AnomalyPublic.model_validate(a),
        )
        for a, c, s in rows
    ]
    if track.status == "gone" and track.ended_comparison_id is not None:
        ended = session.get(Comparison, track.ended_comparison_id)
        if ended is not None:
            timeline.append(
                TrackEventPublic(
                    state="gone",
                    comparison_id=ended.id,
                    scan_id=ended.scan_id,
                    measured_at=measured_at(ended, session.get(Scan, ended.scan_id)),
                )
            )
    elif track.status == "accepted":
        timeline.append(
            TrackEventPublic(
                state="accepted",
                comparison_id=None,
                scan_id=None,
                measured_at=track.ended_at,
                reference_change_id=track.reference_change_id,
            )
        )
    public = track_public(session, track)
    return AnomalyTrackHistoryPublic(**public.model_dump(), timeline=timeline)


def _stat(summary: dict[str, Any] | None, key: str, which: str = "mean") -> float | None:
    value = (summary or {}).get(key)
    if isinstance(value, dict):
        inner = value.get(which)
        return float(inner) if isinstance(inner, int | float) else None
    return float(value) if isinstance(value, int | float) else None


def geometry_point(
    source: str, comparison: Comparison, scan: Scan | None, summary: dict[str, Any] | None
) -> GeometryPointPublic:
    """One scan's tube measures from a TubeProfile summary (diameter and ovality only for a
    circular section, width and height only for a rectangular one)."""
    section = (summary or {}).get("section")
    circular = section in (None, "circular")
    rectangular = section == "rectangular"
    return GeometryPointPublic(
        source="reference" if source == "reference" else "comparison",
        comparison_id=comparison.id,
        scan_id=scan.id if scan is not None else comparison.scan_id,
        measured_at=measured_at(comparison, scan) if scan is not None else None,
        section=section if section in ("circular", "rectangular", "unknown") else None,
        diameter_m=_stat(summary, "diameter_m") if circular else None,
        ovality=_stat(summary, "ovality") if circular else None,
        width_m=_stat(summary, "width_m") if rectangular else None,
        height_m=_stat(summary, "height_m") if rectangular else None,
        gradient_percent=_stat(summary, "gradient_percent"),
        # The clearance is always the comparison scan's (the envelope check runs on it).
        min_clearance_m=_stat(summary, "min_clearance_m") if source != "reference" else None,
    )


def geometry_history(session: Session, segment: Segment) -> list[GeometryPointPublic]:
    """The tube's geometry run by run: each reference once (as its first comparison measured
    it), then each comparison scan (its own measures), by time."""
    rows = session.scalars(
        sa.select(Comparison)
        .where(Comparison.segment_id == segment.id, Comparison.status == "done")
        .order_by(Comparison.scan_id, Comparison.id)
    ).all()
    latest: dict[int, Comparison] = {}
    references: dict[int, Comparison] = {}
    for c in rows:
        latest[c.scan_id] = c
        references.setdefault(c.reference_scan_id, c)
    points = [
        geometry_point("reference", c, session.get(Scan, ref), c.tube_summary)
        for ref, c in references.items()
    ]
    points += [
        geometry_point("comparison", c, session.get(Scan, c.scan_id), c.scan_tube_summary)
        for c in latest.values()
        if c.scan_tube_summary is not None
    ]
    far_past = datetime.min.replace(tzinfo=utcnow().tzinfo)
    return sorted(points, key=lambda p: (p.measured_at or far_past, p.source != "reference"))


@dataclass(frozen=True)
class _Counts:
    open: int
    new: int
    growing: int


def _track_counts(session: Session, segment: Segment) -> _Counts:
    tracks = session.scalars(
        sa.select(AnomalyTrack).where(
            AnomalyTrack.segment_id == segment.id,
            AnomalyTrack.reference_scan_id == segment.reference_scan_id,
            AnomalyTrack.status == "open",
        )
    ).all()
    states = [_latest_state(session, t) for t in tracks]
    return _Counts(len(tracks), states.count("new"), states.count("growing"))


def segment_overview(session: Session, segment: Segment) -> SegmentOverviewPublic:
    last_scan = session.scalar(
        sa.select(Scan).where(Scan.segment_id == segment.id).order_by(Scan.id.desc()).limit(1)
    )
    recent = session.scalars(
        sa.select(Comparison)
        .where(Comparison.segment_id == segment.id, Comparison.status == "done")
        .order_by(Comparison.id.desc())
        .limit(TREND_RUNS)
    ).all()
    counts = [
        int(session.scalar(sa.select(sa.func.count()).where(Anomaly.comparison_id == c.id)) or 0)
        for c in reversed(recent)
    ]
    trend = "none"
    if len(counts) >= 2:
        trend = (
            "rising"
            if counts[-1] > counts[-2]
            else "falling"
            if counts[-1] < counts[-2]
            else "steady"
        )
    latest = session.scalar(
        sa.select(Comparison)
        .where(Comparison.segment_id == segment.id)
        .order_by(Comparison.id.desc())
        .limit(1)
    )
    alarm = session.scalar(
        sa.select(Alarm)
        .where(Alarm.segment_id == segment.id, Alarm.status == "active")
        .order_by(Alarm.id.desc())
        .limit(1)
    )
    tracks = _track_counts(session, segment)
    return SegmentOverviewPublic(
        segment=segment_public(session, segment),
        last_run=(
            LastRunPublic(
                scan_id=last_scan.id,
                mover_run_id=last_scan.mover_run_id,
                measured_at=last_scan.captured_at or last_scan.uploaded_at,
            )
            if last_scan is not None
            else None
        ),
        latest_comparison=comparison_public(session, latest) if latest is not None else None,
        open_alarm_level=alarm.level if alarm is not None else None,
        open_alarm_id=alarm.id if alarm is not None else None,
        open_tracks=tracks.open,
        new_tracks=tracks.new,
        growing_tracks=tracks.growing,
        anomaly_counts=counts,
        trend=trend,
    )


def tube_overview(session: Session, tube: Tube) -> TubeOverviewPublic:
    """Every segment of a tube along its chainage: last run, open alarm, tracks and trend."""
    segments = session.scalars(
        sa.select(Segment).where(Segment.tube_id == tube.id).order_by(Segment.chainage_start_m)
    ).all()
    rows = [segment_overview(session, s) for s in segments]
    return TubeOverviewPublic(
        tube=tube_public(session, tube),
        chainage_start_m=segments[0].chainage_start_m if segments else None,
        chainage_end_m=max(s.chainage_end_m for s in segments) if segments else None,
        open_alarms=sum(1 for r in rows if r.open_alarm_level is not None),
        segments=rows,
    )
