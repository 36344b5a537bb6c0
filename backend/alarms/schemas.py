"""Schemas of alarms, alarm rules and webhook endpoints (same families as backend.schemas)."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from backend.schemas import Text

EventName = Literal["alarm.raised", "alarm.cleared", "comparison.failed"]


class _Public(BaseModel):
    model_config = ConfigDict(from_attributes=True)


# --- alarm rules ------------------------------------------------------------------------


class AlarmRuleCreate(BaseModel):
    """Thresholds in metres; an anomaly in the vehicle envelope is critical regardless."""

    model_config = ConfigDict(allow_inf_nan=False)

    warning_deviation_m: float = Field(default=0.05, gt=0, le=100.0, allow_inf_nan=False)
    critical_deviation_m: float = Field(default=0.20, gt=0, le=100.0, allow_inf_nan=False)
    warning_size_m: float = Field(default=0.25, gt=0, le=1000.0, allow_inf_nan=False)
    critical_size_m: float = Field(default=1.0, gt=0, le=1000.0, allow_inf_nan=False)
    min_points: int = Field(default=30, ge=0, le=2**31 - 1)

    @model_validator(mode="after")
    def _ordered(self) -> AlarmRuleCreate:
        if self.critical_deviation_m < self.warning_deviation_m:
            raise ValueError("critical_deviation_m must be >= warning_deviation_m")
        if self.critical_size_m < self.warning_size_m:
            raise ValueError("critical_size_m must be >= warning_size_m")
        return self


class AlarmRulePublic(AlarmRuleCreate, _Public):
    id: int
    tube_id: int
    segment_id: int | None
    updated_at: datetime


class AlarmRulesPublic(BaseModel):
    data: list[AlarmRulePublic]
    count: int


# --- alarms -----------------------------------------------------------------------------


class AlarmPublic(_Public):
    id: int
    segment_id: int
    status: Literal["active", "cleared"]
    level: Literal["warning", "critical"]
    chainage_m: float
    anomaly_count: int
    summary: dict[str, Any]
    raised_by_comparison_id: int | None
    last_comparison_id: int | None
    cleared_by_comparison_id: int | None
    raised_at: datetime
    cleared_at: datetime | None
    acknowledged_at: datetime | None
    acknowledged_by: str | None
    acknowledge_note: str


class AlarmsPublic(BaseModel):
    data: list[AlarmPublic]
    count: int


class AlarmAcknowledge(BaseModel):
    note: Text = ""


# --- webhook endpoints ------------------------------------------------------------------


WebhookURL = Annotated[str, Field(min_length=1, max_length=2000)]
Events = Annotated[list[EventName], Field(min_length=1, max_length=10)]


class WebhookCreate(BaseModel):
    url: WebhookURL
    secret: str | None = Field(
        default=None,
        max_length=200,
        description="whsec_<base64 of 24-64 bytes>; generated when omitted.",
    )
    events: Events
    description: Text = ""


class WebhookUpdate(BaseModel):
    url: WebhookURL | None = Field(
        default=None, description="A new receiver, checked by the SSRF guard as at registration."
    )
    enabled: bool | None = None
    events: Events | None = None


class WebhookPublic(_Public):
    """An endpoint as listed: the secret is never shown after creation."""

    id: int
    url: str
    events: list[str]
    description: str
    enabled: bool
    disabled_reason: str | None
    disabled_at: datetime | None
    created_at: datetime


class WebhookCreatedPublic(WebhookPublic):
    secret: str = Field(description="The signing secret; shown once, in this answer only.")


class WebhooksPublic(BaseModel):
    data: list[WebhookPublic]
    count: int


class AttemptPublic(_Public):
    number: int
    outcome: str
    attempted_at: datetime
    status_code: int | None
    error: str | None
    duration_s: float
    response_excerpt: str
    retry_after_s: float | None


class DeliveryPublic(_Public):
    """One outbox message of an endpoint, with its attempts (the delivery log)."""

    id: int
    msg_id: str = Field(description="The webhook-id of every attempt of this message.")
    endpoint_id: int
    event_type: str
    occurred_at: datetime
    data: dict[str, Any]
    status: Literal["pending", "delivered", "failed", "cancelled"]
    attempts: int
    next_attempt_at: datetime
    last_status_code: int | None
    last_error: str | None
    delivered_at: datetime | None
    created_at: datetime
    log: list[AttemptPublic] = []


class DeliveriesPublic(BaseModel):
    data: list[DeliveryPublic]
    count: int
