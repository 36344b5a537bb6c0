"""Thin Celery tasks: they take ids, the work lives in worker.comparison."""

from __future__ import annotations

import random

from celery import Task

from backend.core.broker import COMPARE_TASK, REQUEST_ID_TASK_HEADER
from backend.core.logs import log_context
from worker.app import app, settings
from worker.comparison import TransientError, mark_failed, run_comparison
from worker.context import current_context
from worker.delivery_tasks import deliver_webhook, dispatch

__all__ = ["compare_scans", "deliver_webhook"]


def retry_delay_s(retries: int) -> float:
    """Exponential backoff with jitter, capped at five minutes."""
    base = settings.task_retry_backoff_s * 2.0**retries
    return min(base, 300.0) * random.uniform(0.75, 1.25)


@app.task(name=COMPARE_TASK, bind=True, acks_late=True, max_retries=settings.task_max_retries)
def compare_scans(self: Task, comparison_id: int) -> str:
    """Compare a scan with its segment's reference and store the result (job row by id)."""
    with log_context(request=queued_by(self), job=comparison_id):
        try:
            outcome = run_comparison(current_context(), comparison_id)
        except TransientError as exc:
            if self.request.retries >= self.max_retries:
                mark_failed(current_context(), comparison_id, f"gave up after retries: {exc}")
                raise
            raise self.retry(exc=exc, countdown=retry_delay_s(self.request.retries)) from exc
        dispatch(outcome.messages)  # webhooks of the alarm raised or cleared, or of the failure
        return f"{outcome.status}: {outcome.detail}"


def queued_by(task: Task) -> str | None:
    """The id of the API request that queued this message (none for a recovery's re-queue)."""
    value = getattr(task.request, REQUEST_ID_TASK_HEADER, None)
    if value is None:
        value = (getattr(task.request, "headers", None) or {}).get(REQUEST_ID_TASK_HEADER)
    return str(value) if value else None
