"""Movers and their scanners (admin writes, operator reads)."""

import sqlalchemy as sa
from fastapi import APIRouter

from backend.api.deps import AdminUser, Id, Limit, OperatorUser, SessionDep, Skip
from backend.api.edge import BoundedRoute
from backend.core.db import get_or_404, page
from backend.models import Mover
from backend.schemas import MoverCreate, MoverPublic, MoversPublic, MoverUpdate
from backend.services.movers import create_mover, update_mover

router = APIRouter(prefix="/movers", tags=["movers"], route_class=BoundedRoute)


@router.post("", response_model=MoverPublic, status_code=201)
def create(session: SessionDep, _: AdminUser, data: MoverCreate) -> MoverPublic:
    """Record a mover; its ``sensor`` is what scans uploaded with its ``mover_id`` are given."""
    mover = create_mover(session, data)
    session.commit()
    return MoverPublic.model_validate(mover)


@router.get("", response_model=MoversPublic)
def list_movers(
    session: SessionDep, _: OperatorUser, skip: Skip = 0, limit: Limit = 100
) -> MoversPublic:
    rows, count = page(session, sa.select(Mover).order_by(Mover.id), skip, limit)
    return MoversPublic(data=[MoverPublic.model_validate(m) for m in rows], count=count)


@router.get("/{mover_id}", response_model=MoverPublic)
def read(session: SessionDep, _: OperatorUser, mover_id: Id) -> MoverPublic:
    return MoverPublic.model_validate(get_or_404(session, Mover, mover_id))


@router.patch("/{mover_id}", response_model=MoverPublic)
def update(session: SessionDep, _: AdminUser, mover_id: Id, data: MoverUpdate) -> MoverPublic:
    """Change a mover's name, description or sensor (stored scans keep their geometry)."""
    mover = get_or_404(session, Mover, mover_id)
    update_mover(session, mover, data)
    session.commit()
    return MoverPublic.model_validate(mover)
