"""Alarm and webhook tables (migration 0002), on the same ``Base`` as backend.models.

alarm_rules          thresholds per tube, overridden per segment (segment_id set)
alarms               one row per raised alarm of a segment; at most one open per segment
webhook_endpoints    admin-registered receivers (URL, secret, event types)
webhook_messages     the outbox: one row per (event, endpoint), written in the transaction that
                     raised or cleared the alarm or failed the comparison; its ``msg_id`` is the
                     webhook-id of every attempt, and ``next_attempt_at`` is the schedule
webhook_attempts     the delivery log: one row per attempt
"""

from __future__ import annotations

from datetime import datetime
from typing import Any

import sqlalchemy as sa
from sqlalchemy.orm import Mapped, mapped_column

from backend.models import Base, JSONType, _one_of, utcnow

ALARM_LEVELS = ("warning", "critical")
ALARM_STATUSES = ("active", "cleared")
MESSAGE_STATUSES = ("pending", "delivered", "failed", "cancelled")
"""failed: given up (attempts or time exhausted, URL refused, 410); cancelled: the endpoint
was disabled or deleted before the message went out."""


class AlarmRule(Base):
    """When a comparison's anomalies raise an alarm: the tube's rule, or a segment's override.

    An anomaly is critical when it lies in the vehicle envelope (the core's severity
    "critical"), or reaches a critical threshold; warning when it reaches a warning threshold.
    ``size`` is the anomaly's largest bounding-box extent.
    """

    __tablename__ = "alarm_rules"
    __table_args__ = (
        sa.UniqueConstraint("tube_id", "segment_id", name="uq_alarm_rules_tube_id_segment_id"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    tube_id: Mapped[int] = mapped_column(sa.ForeignKey("tubes.id", ondelete="CASCADE"), index=True)
    segment_id: Mapped[int | None] = mapped_column(
        sa.ForeignKey("segments.id", ondelete="CASCADE"), index=True
    )
    warning_deviation_m: Mapped[float] = mapped_column(sa.Float)
    critical_deviation_m: Mapped[float] = mapped_column(sa.Float)
    warning_size_m: Mapped[float] = mapped_column(sa.Float)
    critical_size_m: Mapped[float] = mapped_column(sa.Float)
    min_points: Mapped[int] = mapped_column(sa.Integer, default=0)
    """Anomalies with fewer points never alarm (noise), unless in the envelope."""
    updated_at: Mapped[datetime] = mapped_column(default=utcnow)


class Alarm(Base):
    """An alarm of a segment, raised by one comparison and cleared by a later one."""

    __tablename__ = "alarms"
    __table_args__ = (_one_of("level", ALARM_LEVELS), _one_of("status", ALARM_STATUSES))

    id: Mapped[int] = mapped_column(primary_key=True)
    segment_id: Mapped[int] = mapped_column(
        sa.ForeignKey("segments.id", ondelete="CASCADE"), index=True
    )
    status: Mapped[str] = mapped_column(sa.String(16), default="active", index=True)
    level: Mapped[str] = mapped_column(sa.String(16))
    chainage_m: Mapped[float] = mapped_column(sa.Float)
    """Tube chainage of the worst anomaly."""
    anomaly_count: Mapped[int] = mapped_column(sa.Integer)
    summary: Mapped[dict[str, Any]] = mapped_column(JSONType)
    """The worst anomaly, as sent in the webhook (kind, size, deviation, ...)."""
    raised_by_comparison_id: Mapped[int | None] = mapped_column(
        sa.ForeignKey("comparisons.id", ondelete="SET NULL")
    )
    last_comparison_id: Mapped[int | None] = mapped_column(
        sa.ForeignKey("comparisons.id", ondelete="SET NULL")
    )
    cleared_by_comparison_id: Mapped[int | None] = mapped_column(
        sa.ForeignKey("comparisons.id", ondelete="SET NULL")
    )
    raised_at: Mapped[datetime] = mapped_column(default=utcnow)
    cleared_at: Mapped[datetime | None]
    acknowledged_at: Mapped[datetime | None]
    acknowledged_by: Mapped[str | None] = mapped_column(sa.String(200))
    acknowledged_by_token_id: Mapped[int | None] = mapped_column(
        sa.ForeignKey("api_tokens.id", ondelete="SET NULL")
    )
    acknowledge_note: Mapped[str] = mapped_column(sa.Text, default="")


class WebhookEndpoint(Base):
    """A receiver registered by an admin; the secret signs, it is never shown again."""

    __tablename__ = "webhook_endpoints"

    id: Mapped[int] = mapped_column(primary_key=True)
    url: Mapped[str] = mapped_column(sa.String(2000))
    secret: Mapped[str] = mapped_column(sa.String(200))
    events: Mapped[list[str]] = mapped_column(JSONType)
    description: Mapped[str] = mapped_column(sa.Text, default="")
    enabled: Mapped[bool] = mapped_column(sa.Boolean, default=True)
    disabled_reason: Mapped[str | None] = mapped_column(sa.Text)
    disabled_at: Mapped[datetime | None]
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    created_by_token_id: Mapped[int | None] = mapped_column(
        sa.ForeignKey("api_tokens.id", ondelete="SET NULL")
    )


class WebhookMessage(Base):
    """One event for one endpoint (the outbox row); ``msg_id`` is fixed at creation."""

    __tablename__ = "webhook_messages"
    __table_args__ = (_one_of("status", MESSAGE_STATUSES),)

    id: Mapped[int] = mapped_column(primary_key=True)
    msg_id: Mapped[str] = mapped_column(sa.String(64), unique=True)
    endpoint_id: Mapped[int] = mapped_column(
        sa.ForeignKey("webhook_endpoints.id", ondelete="CASCADE"), index=True
    )
    event_type: Mapped[str] = mapped_column(sa.String(32))
    occurred_at: Mapped[datetime] = mapped_column(default=utcnow)
    data: Mapped[dict[str, Any]] = mapped_column(JSONType)
    alarm_id: Mapped[int | None] = mapped_column(sa.ForeignKey("alarms.id", ondelete="SET NULL"))
    comparison_id: Mapped[int | None] = mapped_column(
        sa.ForeignKey("comparisons.id", ondelete="SET NULL")
    )
    status: Mapped[str] = mapped_column(sa.String(16), default="pending", index=True)
    attempts: Mapped[int] = mapped_column(sa.Integer, default=0)
    first_attempt_at: Mapped[datetime | None]
    next_attempt_at: Mapped[datetime] = mapped_column(default=utcnow, index=True)
    dispatched_at: Mapped[datetime | None]
    """When a task for it was last put on the queue (the sweep re-sends after a lease)."""
    locked_until: Mapped[datetime | None]
    lock_owner: Mapped[str | None] = mapped_column(sa.String(200))
    last_status_code: Mapped[int | None] = mapped_column(sa.Integer)
    last_error: Mapped[str | None] = mapped_column(sa.Text)
    delivered_at: Mapped[datetime | None]
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class WebhookAttempt(Base):
    """One delivery attempt of a message, as the delivery log shows it."""

    __tablename__ = "webhook_attempts"

    id: Mapped[int] = mapped_column(primary_key=True)
    message_id: Mapped[int] = mapped_column(
        sa.ForeignKey("webhook_messages.id", ondelete="CASCADE"), index=True
    )
    endpoint_id: Mapped[int] = mapped_column(
        sa.ForeignKey("webhook_endpoints.id", ondelete="CASCADE"), index=True
    )
    number: Mapped[int] = mapped_column(sa.Integer)
    outcome: Mapped[str] = mapped_column(sa.String(16))
    attempted_at: Mapped[datetime]
    status_code: Mapped[int | None] = mapped_column(sa.Integer)
    error: Mapped[str | None] = mapped_column(sa.Text)
    duration_s: Mapped[float] = mapped_column(sa.Float)
    response_excerpt: Mapped[str] = mapped_column(sa.Text, default="")
    retry_after_s: Mapped[float | None] = mapped_column(sa.Float)
