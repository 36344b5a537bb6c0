"""Alarm rules, raising and clearing alarms, and the webhook outbox rows that announce them.

Pure functions over a session: the caller owns the transaction. The worker calls
``on_comparison_done`` / ``on_comparison_failed`` inside the transaction that stores the
comparison's result, so the alarm and its outbox rows commit (or vanish) together with it.

One open alarm per segment: a finished comparison whose anomalies meet the rule raises one (or
escalates it from warning to critical); the next finished comparison of that segment with no
anomaly meeting the rule clears it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import sqlalchemy as sa
from sqlalchemy.orm import Session

from backend.alarms.models import Alarm, AlarmRule, WebhookEndpoint, WebhookMessage
from backend.alarms.webhooks import EventType, new_message_id
from backend.core.errors import ServiceError
from backend.models import Anomaly, ApiToken, Comparison, Segment, Tube, utcnow

DELIVER_TASK = "tubewatch.deliver_webhook"
"""Task name of one delivery attempt (payload: the outbox row's id)."""

LEVEL_RANK = {"warning": 1, "critical": 2}


@dataclass(frozen=True)
class Thresholds:
    """An alarm rule's values; the defaults apply where no rule is stored.

    deviation: an anomaly's ``max_deviation_m``; size: its largest bounding-box extent.
    """

    warning_deviation_m: float = 0.05
    critical_deviation_m: float = 0.20
    warning_size_m: float = 0.25
    critical_size_m: float = 1.0
    min_points: int = 30


def rule_for(session: Session, segment: Segment) -> Thresholds:
    """The segment's override, else its tube's rule, else the defaults."""
    rows = session.scalars(
        sa.select(AlarmRule).where(
            AlarmRule.tube_id == segment.tube_id,
            sa.or_(AlarmRule.segment_id == segment.id, AlarmRule.segment_id.is_(None)),
        )
    ).all()
    rows = sorted(rows, key=lambda r: r.segment_id is None)  # the override first
    if not rows:
        return Thresholds()
    r = rows[0]
    return Thresholds(
        r.warning_deviation_m,
        r.critical_deviation_m,
        r.warning_size_m,
        r.critical_size_m,
        r.min_points,
    )


def anomaly_size_m(anomaly: Anomaly) -> float:
    return max(hi - lo for lo, hi in zip(anomaly.bbox_min, anomaly.bbox_max, strict=True))


def anomaly_level(anomaly: Anomaly, rule: Thresholds) -> str | None:
    """ "critical", "warning" or None for one anomaly under ``rule``."""
    # Anything inside the vehicle envelope is critical, whatever its size.
    if anomaly.in_envelope or anomaly.severity == "critical":
        return "critical"
    if anomaly.n_points < rule.min_points:
        return None
    size = anomaly_size_m(anomaly)
    if anomaly.max_deviation_m >= rule.critical_deviation_m or size >= rule.critical_size_m:
        return "critical"
    if anomaly.max_deviation_m >= rule.warning_deviation_m or size >= rule.warning_size_m:
        return "warning"
    return None


def anomaly_summary(anomaly: Anomaly) -> dict[str, Any]:
    """The JSON summary of an anomaly sent in webhooks and kept on the alarm."""
    return {
        "id": anomaly.id,
        "kind": anomaly.kind,
        "severity": anomaly.severity,
        "in_envelope": anomaly.in_envelope,
        "max_deviation_m": round(anomaly.max_deviation_m, 4),
        "size_m": round(anomaly_size_m(anomaly), 4),
        "n_points": anomaly.n_points,
        "centroid": [round(v, 4) for v in anomaly.centroid],
    }


def _event_data(
    session: Session, segment: Segment, alarm: Alarm, public_url: str
) -> dict[str, Any]:
    tube = session.get(Tube, segment.tube_id)
    return {
        "tube": tube.name if tube else str(segment.tube_id),
        "segment": segment.name,
        "chainage_m": round(alarm.chainage_m, 3),
        "level": alarm.level,
        "anomaly": dict(alarm.summary, count=alarm.anomaly_count),
        "dashboard_url": f"{public_url.rstrip('/')}/dashboard/#alarm-{alarm.id}",
        "alarm_id": alarm.id,
        "comparison_id": alarm.last_comparison_id,
    }


def add_messages(
    session: Session,
    event_type: str,
    data: dict[str, Any],
    *,
    alarm_id: int | None = None,
    comparison_id: int | None = None,
) -> list[WebhookMessage]:
    """Outbox rows for every enabled endpoint subscribed to ``event_type`` (flushed, with ids)."""
    endpoints = session.scalars(
        sa.select(WebhookEndpoint).where(WebhookEndpoint.enabled.is_(True))
    ).all()
    now = utcnow()
    rows = [
        WebhookMessage(
            msg_id=new_message_id(),
            endpoint_id=e.id,
            event_type=EventType(event_type).value,
            occurred_at=now,
            data=data,
            alarm_id=alarm_id,
            comparison_id=comparison_id,
            status="pending",
            attempts=0,
            next_attempt_at=now,
        )
        for e in endpoints
        if event_type in e.events
    ]
    session.add_all(rows)
    session.flush()
    return rows


def on_comparison_done(
    session: Session, comparison_id: int, anomalies: Sequence[Anomaly], public_url: str
) -> list[int]:
    """Raise, escalate or clear the segment's alarm; the new outbox rows' ids."""
    comparison = session.get(Comparison, comparison_id)
    assert comparison is not None
    segment = session.get(Segment, comparison.segment_id)
    assert segment is not None
    session.flush()  # the anomalies get their ids for the summary
    rule = rule_for(session, segment)
    hits = [(LEVEL_RANK[lv], a) for a in anomalies if (lv := anomaly_level(a, rule))]
    open_alarm = session.scalars(
        sa.select(Alarm).where(Alarm.segment_id == segment.id, Alarm.status == "active")
    ).first()
    if not hits:
        if open_alarm is None:
            return []
        open_alarm.status = "cleared"
        open_alarm.cleared_at = utcnow()
        open_alarm.cleared_by_comparison_id = comparison_id
        open_alarm.last_comparison_id = comparison_id
        session.flush()
        data = _event_data(session, segment, open_alarm, public_url)
        rows = add_messages(
            session,
            EventType.ALARM_CLEARED,
            data,
            alarm_id=open_alarm.id,
            comparison_id=comparison_id,
        )
        return [r.id for r in rows]

    rank, worst = max(hits, key=lambda h: (h[0], h[1].max_deviation_m))
    level = "critical" if rank == 2 else "warning"
    created = open_alarm is None
    escalated = open_alarm is not None and LEVEL_RANK[open_alarm.level] < rank
    if open_alarm is None:
        open_alarm = Alarm(
            segment_id=segment.id, status="active", raised_by_comparison_id=comparison_id
        )
        session.add(open_alarm)
    open_alarm.level = max(open_alarm.level or level, level, key=LEVEL_RANK.__getitem__)
    open_alarm.chainage_m = worst.chainage_m
    open_alarm.anomaly_count = len(hits)
    open_alarm.summary = anomaly_summary(worst)
    open_alarm.last_comparison_id = comparison_id
    session.flush()
    if not (created or escalated):
        return []  # still active and already announced (a re-run announces nothing new)
    data = _event_data(session, segment, open_alarm, public_url)
    rows = add_messages(
        session, EventType.ALARM_RAISED, data, alarm_id=open_alarm.id, comparison_id=comparison_id
    )
    return [r.id for r in rows]


def on_comparison_failed(
    session: Session, comparison_id: int, reason: str, public_url: str
) -> list[int]:
    """Outbox rows of a comparison.failed event; their ids."""
    comparison = session.get(Comparison, comparison_id)
    if comparison is None:
        return []
    segment = session.get(Segment, comparison.segment_id)
    assert segment is not None
    tube = session.get(Tube, segment.tube_id)
    data = {
        "tube": tube.name if tube else str(segment.tube_id),
        "segment": segment.name,
        "chainage_m": round(segment.chainage_start_m, 3),
        "level": "failed",
        "anomaly": {},
        "dashboard_url": f"{public_url.rstrip('/')}/dashboard/#comparison-{comparison_id}",
        "comparison_id": comparison_id,
        "error": reason[:1000],
    }
    rows = add_messages(session, EventType.COMPARISON_FAILED, data, comparison_id=comparison_id)
    return [r.id for r in rows]


def acknowledge(alarm: Alarm, token: ApiToken, note: str) -> None:
    alarm.acknowledged_at = utcnow()
    alarm.acknowledged_by = token.name
    alarm.acknowledged_by_token_id = token.id
    alarm.acknowledge_note = note


# --- endpoints and replay (for the routes) ---------------------------------------------


def register_endpoint(
    session: Session, url: str, secret: str | None, events: list[str], description: str,
    allowed_hosts: str, token: ApiToken,
) -> tuple[WebhookEndpoint, str]:  # fmt: skip
    """A new endpoint after the SSRF guard and the secret's format are checked (422 naming why).

    Returns (endpoint, secret), the secret generated when none was given.
    """
    from backend.alarms.webhooks import generate_secret
    from backend.alarms.webhooks.signing import secret_key

    checked = checked_url(url, allowed_hosts)
    secret = secret or generate_secret()
    try:
        secret_key(secret)
    except ValueError as exc:
        raise ServiceError(422, f"webhook secret refused: {exc}", problem="bad-secret") from exc
    endpoint = WebhookEndpoint(
        url=checked, secret=secret, events=sorted(set(events)), description=description,
        enabled=True, created_by_token_id=token.id,
    )  # fmt: skip
    session.add(endpoint)
    session.flush()
    return endpoint, secret


def checked_url(url: str, allowed_hosts: str) -> str:
    """A webhook URL as the SSRF guard parsed it; 422 naming why the guard refuses it."""
    from backend.alarms.webhooks import UnsafeWebhookURL, check_url, parse_allowed_hosts

    try:
        return check_url(url, parse_allowed_hosts(allowed_hosts), resolve_timeout_s=5.0).url
    except UnsafeWebhookURL as exc:
        raise ServiceError(
            422, f"webhook URL refused: {exc.reason}", problem="webhook-url-refused"
        ) from exc


def set_endpoint_enabled(session: Session, endpoint: WebhookEndpoint, enabled: bool) -> None:
    """Enable, or disable and cancel its pending messages."""
    endpoint.enabled = enabled
    endpoint.disabled_at = None if enabled else utcnow()
    endpoint.disabled_reason = None if enabled else "disabled by an admin"
    if not enabled:
        cancel_pending(session, endpoint.id, "the endpoint was disabled")


def cancel_pending(session: Session, endpoint_id: int, reason: str) -> None:
    session.execute(
        sa.update(WebhookMessage)
        .where(WebhookMessage.endpoint_id == endpoint_id, WebhookMessage.status == "pending")
        .values(status="cancelled", last_error=reason, locked_until=None)
    )


def replay(session: Session, message: WebhookMessage) -> None:
    """Send a message again, with its webhook-id and body unchanged; a fresh retry budget."""

    endpoint = session.get(WebhookEndpoint, message.endpoint_id)
    if endpoint is None or not endpoint.enabled:
        raise ServiceError(409, "the endpoint is disabled: enable it before replaying")
    if message.status == "pending":
        raise ServiceError(409, f"message {message.id} is still pending")
    message.status = "pending"
    message.attempts = 0
    message.first_attempt_at = None
    message.next_attempt_at = utcnow()
    message.dispatched_at = utcnow()
    message.delivered_at = None
