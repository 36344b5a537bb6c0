"""The Celery application of the worker: ``celery -A worker.app worker`` (or ``python -m worker``).

The same task code runs on Redis (REDIS_URL) and on the embedded SQLite broker.
"""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING, Any

from celery import signals

from backend.core.broker import make_celery, send_comparison
from backend.core.logs import configure_logging
from backend.core.settings import get_settings
from worker import metrics
from worker.context import current_context

if TYPE_CHECKING:  # imported when the worker is ready, as below
    from worker.recovery import Supervisor

log = logging.getLogger(__name__)

settings = get_settings()
# Before anything imports prometheus_client: its multiprocess mode is chosen on import.
_serve_metrics = metrics.prepare(settings)
if _serve_metrics:
    metrics.WorkerMetrics().connect()
app = make_celery(settings, main="tubewatch-worker")
app.conf.include = ["worker.tasks"]

_supervisor: dict[str, Supervisor] = {}
"""The recovery supervisor this worker process runs, under "current" while it is ready."""


@signals.setup_logging.connect
def _setup_logging(**_: Any) -> None:
    """Our handler and format in the main process and every pool process, instead of Celery's
    (connecting this signal is how Celery is told to leave logging alone)."""
    configure_logging(settings.log_format, settings.log_level)


@signals.worker_ready.connect
def _on_ready(sender: Any = None, **_: Any) -> None:
    from worker.recovery import Supervisor

    hostname = getattr(sender, "hostname", None) or "worker"
    ctx = current_context()
    supervisor = Supervisor(ctx, hostname, lambda cid: send_comparison(app, settings, cid))
    supervisor.start()
    _supervisor["current"] = supervisor
    if _serve_metrics:
        metrics.serve(settings)
    log.info("worker %s ready on queue %s", hostname, settings.queue_name)


@signals.worker_shutdown.connect
def _on_shutdown(**_: Any) -> None:
    supervisor = _supervisor.pop("current", None)
    if supervisor is not None:
        supervisor.stop()
