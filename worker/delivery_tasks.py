"""The webhook delivery task and the sweep thread of the worker's main process."""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

from celery import signals

from backend.alarms.rules import DELIVER_TASK
from worker.app import app, settings
from worker.context import current_context
from worker.delivery import Sweeper, attempt, mark_dispatched

_sweeper: dict[str, Sweeper] = {}


def send_delivery(message_id: int) -> None:
    app.send_task(DELIVER_TASK, args=[message_id], queue=settings.queue_name)


def dispatch(message_ids: Iterable[int]) -> None:
    """Send the new outbox rows of a committed transaction now (the sweep is the safety net)."""
    for message_id in mark_dispatched(current_context(), message_ids):
        send_delivery(message_id)


@app.task(name=DELIVER_TASK, acks_late=True)
def deliver_webhook(message_id: int) -> str:
    """One attempt of one outbox message (by id); retries are scheduled in its row."""
    result = attempt(current_context(), message_id)
    return f"{result.status} {result.status_code or ''}".strip()


@signals.worker_ready.connect
def _start_sweeper(**_: Any) -> None:
    sweeper = Sweeper(current_context(), send_delivery)
    sweeper.start()
    _sweeper["current"] = sweeper


@signals.worker_shutdown.connect
def _stop_sweeper(**_: Any) -> None:
    sweeper = _sweeper.pop("current", None)
    if sweeper is not None:
        sweeper.stop()
