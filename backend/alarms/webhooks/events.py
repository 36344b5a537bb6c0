"""What a webhook says: event types and the JSON body sent for them.

The body follows the Standard Webhooks payload structure ``{"type", "timestamp", "data"}``.
It is serialised once per message and those same bytes are signed and sent; a retry of the
message sends them again (the outbox keeps ``occurred_at`` and ``data``, and the serialisation
below is deterministic).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from datetime import UTC, datetime
from enum import StrEnum
from typing import Any


class EventType(StrEnum):
    """The events an endpoint can subscribe to."""

    ALARM_RAISED = "alarm.raised"
    ALARM_CLEARED = "alarm.cleared"
    COMPARISON_FAILED = "comparison.failed"


@dataclass(frozen=True)
class AlarmEventData:
    """The ``data`` object of alarm.raised / alarm.cleared (and, without anomaly, of
    comparison.failed).

    tube, segment: names as shown on the dashboard.
    chainage_m: where along the tube, metres from the tube's zero.
    level: the alarm level ("warning", "critical", ...).
    anomaly: a short JSON-ready summary of the anomaly (class, size, deviation, ...).
    dashboard_url: the page where an operator sees the alarm.
    """

    tube: str
    segment: str
    chainage_m: float
    level: str
    dashboard_url: str
    anomaly: Mapping[str, Any] = field(default_factory=dict)

    def as_data(self) -> dict[str, Any]:
        """The mapping sent as ``data``; the keys are part of the receivers' contract."""
        return {
            "tube": self.tube,
            "segment": self.segment,
            "chainage_m": self.chainage_m,
            "level": self.level,
            "anomaly": dict(self.anomaly),
            "dashboard_url": self.dashboard_url,
        }


def format_timestamp(moment: datetime) -> str:
    """RFC 3339 UTC with a Z, e.g. "2026-03-01T12:00:00.250000Z"; naive datetimes refused."""
    if moment.tzinfo is None:
        raise ValueError("timestamps must be timezone-aware (UTC)")
    return moment.astimezone(UTC).replace(tzinfo=None).isoformat() + "Z"


def encode_body(event_type: str, occurred_at: datetime, data: Mapping[str, Any]) -> bytes:
    """The request body: compact UTF-8 JSON of {"type", "timestamp", "data"}.

    occurred_at: when the event happened (not when this attempt is made), so every attempt of
        one message sends the same bytes.
    Raises ValueError for an unknown event type or data that is not plain JSON (NaN included).
    """
    kind = EventType(event_type)
    envelope = {"type": kind.value, "timestamp": format_timestamp(occurred_at), "data": data}
    try:
        text = json.dumps(envelope, separators=(",", ":"), ensure_ascii=False, allow_nan=False)
    except TypeError as exc:
        raise ValueError(f"webhook data is not JSON-serialisable: {exc}") from exc
    return text.encode("utf-8")
