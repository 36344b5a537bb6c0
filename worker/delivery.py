"""Webhook delivery from the outbox: claim a message, make one attempt, record it, reschedule.

The outbox row is the source of truth, not the broker. A message is *due* when it is pending,
its ``next_attempt_at`` has come and no live attempt holds its lock. A task (by message id)
claims it with one atomic UPDATE that takes the lock and counts the attempt, so a duplicate
task does nothing. The attempt and its consequences (next time, give up, disable the endpoint)
are written in one transaction. ``sweep`` sends a task for every due message that has not been
sent since it became due (or whose task was sent longer than a lease ago and never ran): at
worker start and periodically, so retries hours later, tasks lost with a killed worker and
rows written just before a crash all go out. The webhook-id is the row's ``msg_id``, fixed at
creation, so a receiver sees repeats of one message under one id.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from datetime import datetime, timedelta

import sqlalchemy as sa

from backend.alarms.models import WebhookAttempt, WebhookEndpoint, WebhookMessage
from backend.alarms.rules import cancel_pending
from backend.alarms.webhooks import (
    DeliveryAttempt,
    DeliveryOutcome,
    RetryPolicy,
    deliver,
    next_attempt_delay_s,
    parse_allowed_hosts,
    should_give_up,
)
from backend.alarms.webhooks.ssrf import Resolver, system_resolver
from backend.core.context import ServiceContext
from backend.core.settings import Settings
from backend.models import UTCDateTime, utcnow
from worker.comparison import owner_name, rows_matched

log = logging.getLogger(__name__)


def retry_policy(settings: Settings) -> RetryPolicy:
    """The default schedule of ``backend.alarms.webhooks.retry``, with the base and attempts from
    settings."""
    base = settings.webhook_retry_base_s
    return RetryPolicy(
        base_delay_s=base,
        max_delay_s=max(6 * 3600.0, base),
        max_attempts=settings.webhook_max_attempts,
        min_retry_after_s=min(1.0, base),
    )


def _lock_s(settings: Settings) -> float:
    # deliver() bounds an attempt by the timeout; the margin covers recording it.
    return 2 * settings.webhook_timeout_s + 5.0


@dataclass(frozen=True)
class AttemptResult:
    status: str
    """skipped (not due, or another attempt holds it), delivered, retry, failed, cancelled."""
    status_code: int | None = None
    delay_s: float | None = None


def _due(now: datetime) -> sa.ColumnElement[bool]:
    return sa.and_(
        WebhookMessage.status == "pending",
        WebhookMessage.next_attempt_at <= now,
        sa.or_(WebhookMessage.locked_until.is_(None), WebhookMessage.locked_until < now),
    )


def mark_dispatched(ctx: ServiceContext, ids: Iterable[int]) -> list[int]:
    """Stamp messages as sent to the queue now (the caller sends them); the ids stamped."""
    ids = list(ids)
    if not ids:
        return []
    with ctx.sessions.begin() as session:
        session.execute(
            sa.update(WebhookMessage)
            .where(WebhookMessage.id.in_(ids))
            .values(dispatched_at=utcnow())
            .execution_options(synchronize_session=False)
        )
    return ids


def sweep(ctx: ServiceContext, send: Callable[[int], None], limit: int = 500) -> list[int]:
    """Send a task for each due message not sent since it became due (or sent a lease ago)."""
    now = utcnow()
    lease_ago = now - timedelta(seconds=ctx.settings.webhook_dispatch_lease_s)
    with ctx.sessions() as session:
        ids = list(
            session.scalars(
                sa.select(WebhookMessage.id)
                .where(
                    _due(now),
                    sa.or_(
                        WebhookMessage.dispatched_at.is_(None),
                        WebhookMessage.dispatched_at < WebhookMessage.next_attempt_at,
                        WebhookMessage.dispatched_at < lease_ago,
                    ),
                )
                .order_by(WebhookMessage.next_attempt_at)
                .limit(limit)
            )
        )
    for message_id in mark_dispatched(ctx, ids):
        send(message_id)
    if ids:
        log.info("webhook sweep sent messages %s", ids)
    return ids


def attempt(
    ctx: ServiceContext, message_id: int, *, resolve: Resolver = system_resolver
) -> AttemptResult:
    """Claim a due message, make one attempt and record it (with what follows from it)."""
    settings = ctx.settings
    owner = owner_name()
    now = utcnow()
    with ctx.sessions.begin() as session:
        claimed = session.execute(
            sa.update(WebhookMessage)
            .where(WebhookMessage.id == message_id, _due(now))
            .values(
                locked_until=now + timedelta(seconds=_lock_s(settings)),
                lock_owner=owner,
                attempts=WebhookMessage.attempts + 1,
                first_attempt_at=sa.func.coalesce(
                    WebhookMessage.first_attempt_at, sa.literal(now, UTCDateTime())
                ),
            )
            .execution_options(synchronize_session=False)
        )
        if rows_matched(claimed) != 1:
            return AttemptResult("skipped")
        message = session.get(WebhookMessage, message_id)
        assert message is not None
        endpoint = session.get(WebhookEndpoint, message.endpoint_id)
        assert endpoint is not None
        if not endpoint.enabled:
            message.status, message.locked_until = "cancelled", None
            message.last_error = "the endpoint is disabled"
            return AttemptResult("cancelled")
        job = (
            endpoint.url, [endpoint.secret], message.msg_id, message.event_type,
            dict(message.data), message.occurred_at,
        )  # fmt: skip
        number, endpoint_id = message.attempts, endpoint.id
        first_at = message.first_attempt_at or now

    url, secrets, msg_id, event_type, data, occurred_at = job
    result = deliver(
        url, secrets, msg_id, event_type, data,
        timeout_s=settings.webhook_timeout_s,
        allowed_hosts=parse_allowed_hosts(settings.webhook_allowed_hosts),
        occurred_at=occurred_at, resolve=resolve,
    )  # fmt: skip
    return _record(ctx, message_id, endpoint_id, owner, number, first_at, result)


def _record(
    ctx: ServiceContext, message_id: int, endpoint_id: int, owner: str, number: int,
    first_at: datetime, result: DeliveryAttempt,
) -> AttemptResult:  # fmt: skip
    policy = retry_policy(ctx.settings)
    now = utcnow()
    values: dict[str, object] = {
        "locked_until": None,
        "last_status_code": result.status_code,
        "last_error": result.error,
    }
    outcome, delay = result.outcome, None
    if outcome is DeliveryOutcome.DELIVERED:
        values.update(status="delivered", delivered_at=now)
        status = "delivered"
    elif outcome is DeliveryOutcome.RETRY and not should_give_up(
        number, first_at, now, policy=policy
    ):
        delay = next_attempt_delay_s(number, result.retry_after_s, policy=policy)
        values.update(next_attempt_at=now + timedelta(seconds=delay))
        status = "retry"
    else:
        values.update(status="failed")
        status = "failed"
    with ctx.sessions.begin() as session:
        session.add(
            WebhookAttempt(
                message_id=message_id, endpoint_id=endpoint_id, number=number,
                outcome=outcome.value, attempted_at=result.attempted_at,
                status_code=result.status_code, error=result.error,
                duration_s=result.duration_s, response_excerpt=result.response_excerpt,
                retry_after_s=result.retry_after_s,
            )
        )  # fmt: skip
        mine = session.execute(
            sa.update(WebhookMessage)
            .where(WebhookMessage.id == message_id, WebhookMessage.lock_owner == owner)
            .values(**values)
            .execution_options(synchronize_session=False)
        )
        if rows_matched(mine) != 1:
            log.warning("webhook message %s: lock lost before recording", message_id)
        if outcome is DeliveryOutcome.DISABLED:
            # 410 Gone: the receiver wants no more; nothing else is sent to it.
            session.execute(
                sa.update(WebhookEndpoint)
                .where(WebhookEndpoint.id == endpoint_id)
                .values(enabled=False, disabled_at=now, disabled_reason=result.error)
            )
            cancel_pending(session, endpoint_id, "the endpoint answered 410 Gone")
    log.info("webhook message %s attempt %d: %s %s", message_id, number, status, result.error or "")
    return AttemptResult(status, result.status_code, delay)


class Sweeper:
    """A thread of the worker's main process that runs ``sweep`` now and every interval."""

    def __init__(self, ctx: ServiceContext, send: Callable[[int], None]) -> None:
        self.ctx, self.send = ctx, send
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="tw-webhook-sweep", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)

    def _run(self) -> None:
        while True:
            try:
                sweep(self.ctx, self.send)
            except Exception:
                log.warning("webhook sweep failed", exc_info=True)
            if self._stop.wait(self.ctx.settings.webhook_sweep_interval_s):
                return
