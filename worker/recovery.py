"""Jobs left behind by a dead worker go back on the queue; workers announce themselves.

Neither local broker brings a message back when a worker's main process is killed, and Redis
brings one back only after its visibility timeout: the job table decides. At start-up a worker
re-sends every queued job (a duplicate message is harmless: the claim lets one run through) and
every running job whose heartbeat is stale; while it lives it keeps sweeping for stale ones.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable
from datetime import datetime, timedelta

import sqlalchemy as sa

from backend.alarms.rules import on_comparison_failed
from backend.core.context import ServiceContext
from backend.models import Comparison, WorkerHeartbeat, utcnow
from worker.comparison import MAX_ATTEMPTS, over_budget_reason, rows_matched

log = logging.getLogger(__name__)


def fail_over_budget(ctx: ServiceContext) -> list[int]:
    """Fail the running jobs that have outlived their time budget and its grace.

    Celery kills the pool process of such a job (its native code never saw the soft limit);
    the job row would otherwise look stale and be run again, and killed again.
    """
    settings = ctx.settings
    limit = settings.task_time_limit_s + settings.task_kill_grace_s
    cutoff = utcnow() - timedelta(seconds=limit)
    reason = over_budget_reason(settings.task_time_limit_s) + " (its process was killed)"
    with ctx.sessions.begin() as session:
        ids = list(
            session.scalars(
                sa.select(Comparison.id).where(
                    Comparison.status == "running", Comparison.started_at < cutoff
                )
            )
        )
        for comparison_id in ids:
            failed = session.execute(
                sa.update(Comparison)
                .where(Comparison.id == comparison_id, Comparison.status == "running")
                .values(status="failed", stage="failed", error=reason, finished_at=utcnow())
            )
            if rows_matched(failed) == 1:
                on_comparison_failed(session, comparison_id, reason, settings.public_url)
    if ids:
        log.warning("comparisons %s ran past their time budget: failed", ids)
    return ids


def orphaned_jobs(
    ctx: ServiceContext, *, include_queued: bool, queued_before: datetime | None = None
) -> list[int]:
    """Put stale running jobs back to queued; the ids to re-send: stale ones, every queued one
    if ``include_queued``, else the queued ones created before ``queued_before`` (their message
    may have been lost, e.g. with a broker that restarted empty)."""
    fail_over_budget(ctx)
    stale = utcnow() - timedelta(seconds=ctx.settings.stale_after_s)
    is_stale = sa.and_(
        Comparison.status == "running",
        sa.or_(Comparison.heartbeat_at.is_(None), Comparison.heartbeat_at < stale),
    )
    with ctx.sessions.begin() as session:
        stale_ids = list(session.scalars(sa.select(Comparison.id).where(is_stale)))
        if stale_ids:
            session.execute(
                sa.update(Comparison)
                .where(Comparison.id.in_(stale_ids), is_stale, Comparison.attempts >= MAX_ATTEMPTS)
                .values(
                    status="failed",
                    stage="failed",
                    error=f"gave up: {MAX_ATTEMPTS} attempts stopped without finishing",
                    finished_at=utcnow(),
                )
            )
            session.execute(
                sa.update(Comparison)
                .where(Comparison.id.in_(stale_ids), is_stale)
                .values(status="queued", stage="re-queued", owner=None)
            )
        query = sa.select(Comparison.id).where(Comparison.status == "queued")
        if not include_queued:
            again: sa.ColumnElement[bool] = Comparison.id.in_(stale_ids or [-1])
            if queued_before is not None:
                again = sa.or_(again, Comparison.created_at < queued_before)
            query = query.where(again)
        return list(session.scalars(query.order_by(Comparison.id)))


def requeue_orphans(
    ctx: ServiceContext,
    send: Callable[[int], None],
    *,
    include_queued: bool,
    queued_before: datetime | None = None,
) -> list[int]:
    ids = orphaned_jobs(ctx, include_queued=include_queued, queued_before=queued_before)
    for comparison_id in ids:
        send(comparison_id)
    if ids:
        log.info("re-queued comparisons %s", ids)
    return ids


def beat(ctx: ServiceContext, hostname: str) -> None:
    """Record that this worker is alive (health counts fresh rows)."""
    now = utcnow()
    with ctx.sessions.begin() as session:
        row = session.get(WorkerHeartbeat, hostname)
        if row is None:
            session.add(
                WorkerHeartbeat(
                    hostname=hostname,
                    pid=os.getpid(),
                    queue=ctx.settings.queue_name,
                    started_at=now,
                    last_seen_at=now,
                )
            )
        else:
            row.pid, row.last_seen_at = os.getpid(), now


def prune_local_broker(ctx: ServiceContext, older_than_s: float = 86400.0) -> int:
    """Delete consumed messages from the SQLite broker (kombu never deletes its rows)."""
    import sqlite3
    from datetime import datetime

    url = ctx.settings.celery_broker_url
    if not url.startswith("sqla+sqlite:///"):
        return 0
    path = url.removeprefix("sqla+sqlite:///")
    # kombu stamps rows with naive local time when it takes them off the queue.
    cutoff = (datetime.now() - timedelta(seconds=older_than_s)).strftime("%Y-%m-%d %H:%M:%S.%f")
    connection = sqlite3.connect(path, timeout=30)
    try:
        with connection:
            cursor = connection.execute(
                "DELETE FROM kombu_message WHERE visible = 0 AND timestamp < ?", (cutoff,)
            )
        return cursor.rowcount
    except sqlite3.OperationalError:  # no table yet, or busy: next sweep
        return 0
    finally:
        connection.close()


def forget(ctx: ServiceContext, hostname: str) -> None:
    with ctx.sessions.begin() as session:
        session.execute(sa.delete(WorkerHeartbeat).where(WorkerHeartbeat.hostname == hostname))


class Supervisor:
    """The worker main process's thread: heartbeat, and a sweep for stale jobs."""

    def __init__(self, ctx: ServiceContext, hostname: str, send: Callable[[int], None]) -> None:
        self.ctx, self.hostname, self.send = ctx, hostname, send
        self._sent: dict[int, float] = {}
        """When this process last re-sent a queued job (so a long queue is not re-sent at
        every sweep)."""
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="tw-supervisor", daemon=True)

    def start(self) -> None:
        beat(self.ctx, self.hostname)
        requeue_orphans(self.ctx, self.send, include_queued=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        try:
            forget(self.ctx, self.hostname)
        except Exception:
            log.warning("could not remove the heartbeat row of %s", self.hostname, exc_info=True)

    def _sweep(self) -> None:
        """Stale and over-budget jobs, and queued jobs whose message may be lost."""
        after = self.ctx.settings.requeue_queued_after_s
        now = time.monotonic()

        def send(comparison_id: int) -> None:
            if now - self._sent.get(comparison_id, -1e18) >= after:
                self._sent[comparison_id] = now
                self.send(comparison_id)

        queued_before = utcnow() - timedelta(seconds=after)
        requeue_orphans(self.ctx, send, include_queued=False, queued_before=queued_before)

    def _run(self) -> None:
        settings = self.ctx.settings
        next_sweep = settings.recovery_interval_s
        waited = 0.0
        while not self._stop.wait(settings.heartbeat_interval_s):
            waited += settings.heartbeat_interval_s
            try:
                beat(self.ctx, self.hostname)
                if waited >= next_sweep:
                    waited = 0.0
                    self._sweep()
                    prune_local_broker(self.ctx)
            except Exception:
                log.warning("worker supervisor step failed", exc_info=True)
