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
from collections.abc import Callable
from datetime import timedelta

import sqlalchemy as sa

from backend.core.context import ServiceContext
from backend.models import Comparison, WorkerHeartbeat, utcnow
from worker.comparison import MAX_ATTEMPTS

log = logging.getLogger(__name__)


def orphaned_jobs(ctx: ServiceContext, *, include_queued: bool) -> list[int]:
    """Put stale running jobs back to queued; the ids to re-send (stale, and queued if asked)."""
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
            query = query.where(Comparison.id.in_(stale_ids or [-1]))
        return list(session.scalars(query.order_by(Comparison.id)))


def requeue_orphans(
    ctx: ServiceContext, send: Callable[[int], None], *, include_queued: bool
) -> list[int]:
    ids = orphaned_jobs(ctx, include_queued=include_queued)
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
                    requeue_orphans(self.ctx, self.send, include_queued=False)
                    prune_local_broker(self.ctx)
            except Exception:
                log.warning("worker supervisor step failed", exc_info=True)
