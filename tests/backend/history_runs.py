"""Runs of a segment written straight into the database, for the history tests.

Detection results change as the method does, so the tracker is tested on anomalies built here
(rows exactly as the worker writes them), run through the same service function the worker
calls (``track_comparison``), never on the anomaly count of a real detection.
"""

from __future__ import annotations

import secrets
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from typing import Any

from sqlalchemy.orm import Session

from backend.models import Anomaly, Comparison, Scan, Segment
from backend.services.history import change_reference, track_comparison

T0 = datetime(2026, 3, 1, 8, 0, tzinfo=UTC)


@dataclass(frozen=True)
class Sighting:
    """One anomaly of a run: centred at ``centroid`` (segment frame, m), a cube of ``size_m``."""

    centroid: tuple[float, float, float]
    size_m: float
    max_deviation_m: float
    kind: str = "appeared"


def add_scan(session: Session, segment: Segment, kind: str, captured_at: datetime) -> Scan:
    scan = Scan(
        segment_id=segment.id,
        kind=kind,
        sha256=secrets.token_hex(32),
        path=f"scans/{secrets.token_hex(8)}.pcd",
        format="pcd",
        size_bytes=1000,
        original_filename=f"{kind}.pcd",
        point_count=1000,
        finite_point_count=1000,
        fields={},
        bbox_min=[0.0, -1.2, 0.0],
        bbox_max=[segment.chainage_end_m - segment.chainage_start_m, 1.2, 2.4],
        sensor={},
        captured_at=captured_at,
    )
    session.add(scan)
    session.flush()
    return scan


def add_reference(session: Session, segment: Segment, captured_at: datetime = T0) -> Scan:
    scan = add_scan(session, segment, "reference", captured_at)
    change_reference(session, segment, scan, reason="the segment's first scan", token=None)
    session.commit()
    return scan


def add_run(
    session: Session,
    segment: Segment,
    sightings: list[Sighting],
    *,
    day: int,
    scan: Scan | None = None,
    tube_summary: dict[str, Any] | None = None,
    scan_tube_summary: dict[str, Any] | None = None,
    track: bool = True,
) -> Comparison:
    """A finished comparison of a new scan (``day`` days after T0) with these anomalies."""
    when = T0 + timedelta(days=day)
    scan = scan or add_scan(session, segment, "comparison", when)
    assert segment.reference_scan_id is not None
    comparison = Comparison(
        segment_id=segment.id,
        reference_scan_id=segment.reference_scan_id,
        scan_id=scan.id,
        status="done",
        progress=1.0,
        stage="done",
        threshold_m=0.02,
        params={},
        tube_summary=tube_summary,
        scan_tube_summary=scan_tube_summary,
        trigger="test",
        attempts=1,
        created_at=when,
        finished_at=when,
    )
    session.add(comparison)
    session.flush()
    for i, s in enumerate(sightings):
        half = s.size_m / 2
        session.add(
            Anomaly(
                comparison_id=comparison.id,
                segment_id=segment.id,
                index=i,
                kind=s.kind,
                centroid=list(s.centroid),
                bbox_min=[v - half for v in s.centroid],
                bbox_max=[v + half for v in s.centroid],
                local_chainage_m=s.centroid[0],
                chainage_m=segment.chainage_start_m + s.centroid[0],
                max_deviation_m=s.max_deviation_m,
                mean_deviation_m=s.max_deviation_m / 2,
                n_points=100,
                severity="medium",
                in_envelope=False,
            )
        )
    session.flush()
    if track:
        track_comparison(session, comparison.id)
    session.commit()
    return comparison
