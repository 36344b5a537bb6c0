"""Tubes and their segments (admin writes, operator reads)."""

import sqlalchemy as sa
from fastapi import APIRouter

from backend.api.deps import AdminUser, Id, Limit, OperatorUser, SessionDep, Skip
from backend.api.edge import BoundedRoute
from backend.core.db import get_or_404, page
from backend.models import Segment, Tube
from backend.schemas import (
    SegmentCreate,
    SegmentPublic,
    SegmentsPublic,
    TubeCreate,
    TubePublic,
    TubesPublic,
)
from backend.services.tubes import create_segment, create_tube, segment_public, tube_public

router = APIRouter(tags=["tubes"], route_class=BoundedRoute)


@router.post("/tubes", response_model=TubePublic, status_code=201)
def create(session: SessionDep, _: AdminUser, data: TubeCreate) -> TubePublic:
    tube = create_tube(session, data)
    session.commit()
    return tube_public(session, tube)


@router.get("/tubes", response_model=TubesPublic)
def list_tubes(
    session: SessionDep, _: OperatorUser, skip: Skip = 0, limit: Limit = 100
) -> TubesPublic:
    rows, count = page(session, sa.select(Tube).order_by(Tube.id), skip, limit)
    return TubesPublic(data=[tube_public(session, t) for t in rows], count=count)


@router.get("/tubes/{tube_id}", response_model=TubePublic)
def read(session: SessionDep, _: OperatorUser, tube_id: Id) -> TubePublic:
    return tube_public(session, get_or_404(session, Tube, tube_id))


@router.post("/tubes/{tube_id}/segments", response_model=SegmentPublic, status_code=201)
def add_segment(
    session: SessionDep, _: AdminUser, tube_id: Id, data: SegmentCreate
) -> SegmentPublic:
    tube = get_or_404(session, Tube, tube_id)
    segment = create_segment(session, tube, data)
    session.commit()
    return segment_public(session, segment)


@router.get("/tubes/{tube_id}/segments", response_model=SegmentsPublic)
def list_segments(
    session: SessionDep, _: OperatorUser, tube_id: Id, skip: Skip = 0, limit: Limit = 100
) -> SegmentsPublic:
    get_or_404(session, Tube, tube_id)
    query = sa.select(Segment).where(Segment.tube_id == tube_id).order_by(Segment.chainage_start_m)
    rows, count = page(session, query, skip, limit)
    return SegmentsPublic(data=[segment_public(session, s) for s in rows], count=count)
