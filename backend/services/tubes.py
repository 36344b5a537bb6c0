"""Tubes and their segments: create them, refuse duplicates and overlaps, say what they hold."""

from __future__ import annotations

import sqlalchemy as sa
from sqlalchemy.orm import Session

from backend.core.errors import ServiceError
from backend.models import Comparison, Scan, Segment, Tube
from backend.schemas import SegmentCreate, SegmentPublic, TubeCreate, TubePublic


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
