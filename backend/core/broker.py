"""The Celery application configuration shared by the API (producer) and the worker.

The API only sends tasks by name (``COMPARE_TASK``) and never imports the worker package.
Broker: Redis when REDIS_URL is set, else a SQLite file under the data directory (a real
broker that a real worker process consumes; see the notes on local brokers: SQLite reads are
atomic where ``filesystem://`` can hand a worker a half-written message).
"""

from __future__ import annotations

from celery import Celery

from backend.core.logs import request_id
from backend.core.settings import Settings

COMPARE_TASK = "tubewatch.compare_scans"
REQUEST_ID_TASK_HEADER = "tubewatch_request_id"
"""The message header with the id of the API request that queued a job (for the job's logs)."""


def make_celery(settings: Settings, main: str = "tubewatch") -> Celery:
    """A Celery app for this deployment; no result backend (the job table is the truth)."""
    app = Celery(main, broker=settings.celery_broker_url)
    transport_options: dict[str, object] = {}
    if settings.uses_redis:
        transport_options["visibility_timeout"] = settings.redis_visibility_timeout_s
        if settings.redis_key_prefix:
            transport_options["global_keyprefix"] = settings.redis_key_prefix
    elif settings.celery_broker_url.startswith("sqla+"):
        settings.data_path.mkdir(parents=True, exist_ok=True)
        # Every transport option of the SQLAlchemy transport goes to create_engine(), where
        # polling_interval is a TypeError; the class attribute is the one place to set it.
        from kombu.transport.sqlalchemy import Transport

        Transport.polling_interval = settings.broker_polling_interval_s
    app.conf.update(
        broker_transport_options=transport_options,
        broker_connection_retry_on_startup=True,
        task_default_queue=settings.queue_name,
        task_ignore_result=True,
        task_acks_late=True,
        task_reject_on_worker_lost=True,
        # The soft limit is the budget (the task fails the job with the reason); the hard one
        # kills a pool process whose native code does not return (recovery fails the job).
        task_soft_time_limit=settings.task_time_limit_s,
        task_time_limit=settings.task_time_limit_s + settings.task_kill_grace_s,
        worker_prefetch_multiplier=1,
        worker_max_tasks_per_child=50,
        worker_hijack_root_logger=False,
        # Remote control, events (Flower, Celery exporters) and the workers' heartbeat need
        # fanout, which the SQLite broker lacks (python -m worker turns heartbeats off there;
        # gossip and mingle it keeps off everywhere).
        worker_enable_remote_control=settings.uses_redis,
        worker_send_task_events=settings.uses_redis,
        task_send_sent_event=settings.uses_redis,
        task_serializer="json",
        accept_content=["json"],
        enable_utc=True,
    )
    return app


def send_comparison(app: Celery, settings: Settings, comparison_id: int) -> None:
    """Enqueue the comparison job (payload: its id only; the current request id as a header)."""
    rid = request_id.get()
    headers = {REQUEST_ID_TASK_HEADER: rid} if rid else None
    app.send_task(COMPARE_TASK, args=[comparison_id], queue=settings.queue_name, headers=headers)
