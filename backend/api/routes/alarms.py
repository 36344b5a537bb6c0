"""Alarms (operators list and acknowledge them) and alarm rules (admins set them)."""

from typing import Literal

import sqlalchemy as sa
from fastapi import APIRouter

from backend.alarms.models import Alarm, AlarmRule
from backend.alarms.rules import acknowledge
from backend.alarms.schemas import (
    AlarmAcknowledge,
    AlarmPublic,
    AlarmRuleCreate,
    AlarmRulePublic,
    AlarmRulesPublic,
    AlarmsPublic,
)
from backend.api.deps import AdminUser, Id, IdQuery, Limit, OperatorUser, SessionDep, Skip
from backend.api.edge import BoundedRoute
from backend.core.db import get_or_404, page
from backend.models import Segment, Tube, utcnow

router = APIRouter(tags=["alarms"], route_class=BoundedRoute)


@router.get("/alarms", response_model=AlarmsPublic)
def list_alarms(
    session: SessionDep,
    _: OperatorUser,
    status: Literal["active", "cleared"] | None = None,
    segment_id: IdQuery = None,
    tube_id: IdQuery = None,
    skip: Skip = 0,
    limit: Limit = 100,
) -> AlarmsPublic:
    """Alarms, newest first; filter by status, segment or tube."""
    query = sa.select(Alarm).order_by(Alarm.id.desc())
    if status:
        query = query.where(Alarm.status == status)
    if segment_id is not None:
        query = query.where(Alarm.segment_id == segment_id)
    if tube_id is not None:
        query = query.join(Segment, Segment.id == Alarm.segment_id).where(
            Segment.tube_id == tube_id
        )
    rows, count = page(session, query, skip, limit)
    return AlarmsPublic(data=[AlarmPublic.model_validate(a) for a in rows], count=count)


@router.get("/alarms/{alarm_id}", response_model=AlarmPublic)
def read_alarm(session: SessionDep, _: OperatorUser, alarm_id: Id) -> AlarmPublic:
    return AlarmPublic.model_validate(get_or_404(session, Alarm, alarm_id))


@router.post("/alarms/{alarm_id}/acknowledge", response_model=AlarmPublic)
def acknowledge_alarm(
    session: SessionDep, token: OperatorUser, alarm_id: Id, data: AlarmAcknowledge
) -> AlarmPublic:
    """Record that an operator has seen the alarm (it stays active until a comparison clears it)."""
    alarm = get_or_404(session, Alarm, alarm_id)
    acknowledge(alarm, token, data.note)
    session.commit()
    return AlarmPublic.model_validate(alarm)


def _put_rule(
    session: SessionDep, tube_id: Id, segment_id: int | None, data: AlarmRuleCreate
) -> AlarmRulePublic:
    rule = session.scalars(
        sa.select(AlarmRule).where(AlarmRule.tube_id == tube_id, AlarmRule.segment_id == segment_id)
        if segment_id is not None
        else sa.select(AlarmRule).where(
            AlarmRule.tube_id == tube_id, AlarmRule.segment_id.is_(None)
        )
    ).first()
    if rule is None:
        rule = AlarmRule(tube_id=tube_id, segment_id=segment_id)
        session.add(rule)
    for name, value in data.model_dump().items():
        setattr(rule, name, value)
    rule.updated_at = utcnow()
    session.commit()
    return AlarmRulePublic.model_validate(rule)


@router.put("/tubes/{tube_id}/alarm-rule", response_model=AlarmRulePublic)
def put_tube_rule(
    session: SessionDep, _: AdminUser, tube_id: Id, data: AlarmRuleCreate
) -> AlarmRulePublic:
    """Set the tube's alarm rule (every segment without its own override uses it)."""
    get_or_404(session, Tube, tube_id)
    return _put_rule(session, tube_id, None, data)


@router.put("/segments/{segment_id}/alarm-rule", response_model=AlarmRulePublic)
def put_segment_rule(
    session: SessionDep, _: AdminUser, segment_id: Id, data: AlarmRuleCreate
) -> AlarmRulePublic:
    """Override the tube's alarm rule for one segment."""
    segment = get_or_404(session, Segment, segment_id)
    return _put_rule(session, segment.tube_id, segment.id, data)


@router.get("/tubes/{tube_id}/alarm-rules", response_model=AlarmRulesPublic)
def tube_rules(session: SessionDep, _: OperatorUser, tube_id: Id) -> AlarmRulesPublic:
    """The tube's rule and its segments' overrides (none stored: the defaults apply)."""
    get_or_404(session, Tube, tube_id)
    rows = session.scalars(
        sa.select(AlarmRule).where(AlarmRule.tube_id == tube_id).order_by(AlarmRule.id)
    ).all()
    return AlarmRulesPublic(data=[AlarmRulePublic.model_validate(r) for r in rows], count=len(rows))
