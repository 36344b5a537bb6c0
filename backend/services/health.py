"""The checks behind GET /api/v1/health: database, migrations, broker, store, workers."""

from __future__ import annotations

from datetime import timedelta

import sqlalchemy as sa

import tubewatch
from backend.core.context import ServiceContext
from backend.core.db import migration_state
from backend.core.storage import StorageUnavailableError
from backend.models import WorkerHeartbeat, utcnow
from backend.schemas import HealthPublic


def _broker(ctx: ServiceContext) -> str:
    url = ctx.settings.celery_broker_url
    if not ctx.settings.uses_redis:
        return "local sqlite broker"
    import redis

    try:
        client = redis.Redis.from_url(url, socket_connect_timeout=1, socket_timeout=1)
        client.ping()
        client.close()
        return "ok (redis)"
    except redis.RedisError as exc:
        return f"unreachable: {exc}"


def _storage(ctx: ServiceContext) -> str:
    try:
        return ctx.storage.check()
    except StorageUnavailableError as exc:
        return f"unavailable: {exc}"


def check_health(ctx: ServiceContext) -> HealthPublic:
    database, migrations, workers = "ok", "at head", 0
    try:
        current, heads = migration_state(ctx.settings, ctx.engine)
        if current != heads:
            migrations = f"at {sorted(current) or 'nothing'}, head is {sorted(heads)}"
        else:
            since = utcnow() - timedelta(seconds=ctx.settings.stale_after_s)
            with ctx.sessions() as session:
                workers = int(
                    session.scalar(
                        sa.select(sa.func.count()).where(WorkerHeartbeat.last_seen_at >= since)
                    )
                    or 0
                )
    except sa.exc.SQLAlchemyError as exc:
        database = f"unreachable: {type(exc).__name__}: {str(exc).splitlines()[0]}"
        migrations = "unknown"
    broker = _broker(ctx)
    storage = _storage(ctx)
    ok = (
        database == "ok"
        and migrations == "at head"
        and not broker.startswith("unreachable")
        and storage.startswith("ok")
    )
    return HealthPublic(
        status="ok" if ok else "degraded",
        mode="embedded" if ctx.settings.embedded else "distributed",
        database=database,
        migrations=migrations,
        broker=broker,
        storage=storage,
        workers=workers,
        version=tubewatch.__version__,
    )
