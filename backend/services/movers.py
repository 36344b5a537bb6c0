"""Mover records: each rail mover's scanner as its calibration states it.

A scan uploaded with a ``mover_id`` stores the mover's geometry (source ``given``) at upload
time; changing the mover later changes the geometry of later scans only.
"""

from __future__ import annotations

import sqlalchemy as sa
from sqlalchemy.orm import Session

from backend.core.errors import ServiceError
from backend.models import Mover, utcnow
from backend.schemas import MoverCreate, MoverUpdate
from tubewatch.scan.geometry import ScannerGeometry, SensorSpec


def _refuse_taken_name(session: Session, name: str, mover_id: int | None = None) -> None:
    query = sa.select(Mover.id).where(Mover.name == name)
    if mover_id is not None:
        query = query.where(Mover.id != mover_id)
    if session.scalar(query) is not None:
        raise ServiceError(409, f"a mover named {name!r} exists already")


def create_mover(session: Session, data: MoverCreate) -> Mover:
    name = data.name.strip()
    _refuse_taken_name(session, name)
    mover = Mover(
        name=name, description=data.description, sensor=data.sensor.model_dump(mode="json")
    )
    session.add(mover)
    session.flush()
    return mover


def update_mover(session: Session, mover: Mover, data: MoverUpdate) -> None:
    if data.name is not None:
        name = data.name.strip()
        _refuse_taken_name(session, name, mover.id)
        mover.name = name
    if data.description is not None:
        mover.description = data.description
    if data.sensor is not None:
        mover.sensor = data.sensor.model_dump(mode="json")
    mover.updated_at = utcnow()


def mover_geometry(session: Session, mover_id: int) -> ScannerGeometry:
    """The geometry a scan of this mover is stored with; 422 naming an unknown mover."""
    mover = session.get(Mover, mover_id)
    if mover is None:
        raise ServiceError(422, f"mover_id {mover_id}: no mover has this id")
    return ScannerGeometry.from_spec(SensorSpec.model_validate(mover.sensor))
