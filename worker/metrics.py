"""Prometheus metrics of a worker, served over HTTP by its main process when
``TUBEWATCH_WORKER_METRICS_PORT`` is set (off by default): tasks received, tasks finished by
name and outcome, and how long they ran.

Tasks run in prefork pool processes (the hard time limit needs a process it can kill), so the
values are kept in prometheus_client's multiprocess mode: every process writes its own to files
in one directory, and the main process's server adds them up at each scrape (pool processes
replaced after ``worker_max_tasks_per_child`` keep their counts). prometheus_client picks the
mode when it is first imported, so ``prepare`` runs before anything imports it
(``worker.app``, first thing). Comparisons and deliveries themselves are read from the database
by the API's /metrics; these series say what the worker processes did with their messages.
"""

from __future__ import annotations

import atexit
import logging
import os
import shutil
import sys
import tempfile
import time
from typing import Any

from backend.core.settings import Settings

log = logging.getLogger(__name__)

MULTIPROCESS_ENV = "PROMETHEUS_MULTIPROC_DIR"
DURATION_BUCKETS_S = (0.01, 0.05, 0.1, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0, 120.0, 300.0, 900.0)
KILLED = {"TimeLimitExceeded": "time_limit", "WorkerLostError": "worker_lost"}
"""Failures the main process records: the pool process died, so no task_postrun came."""


def prepare(settings: Settings) -> bool:
    """Choose the multiprocess directory before prometheus_client is imported (a fresh one,
    removed at exit, unless the operator set one); False when metrics are off."""
    if settings.worker_metrics_port is None:
        return False
    if os.environ.get(MULTIPROCESS_ENV):
        return True  # the operator's directory (and its clearing between runs)
    if "prometheus_client" in sys.modules:
        raise RuntimeError(
            "prometheus_client was imported before the worker chose its metrics directory; "
            f"import worker.app first or set {MULTIPROCESS_ENV}"
        )
    path = tempfile.mkdtemp(prefix="tubewatch-worker-metrics-")
    os.environ[MULTIPROCESS_ENV] = path  # pool processes inherit it
    owner = os.getpid()
    atexit.register(_remove_directory, path, owner)
    return True


def _remove_directory(path: str, owner: int) -> None:
    if os.getpid() == owner:  # never from a pool process exiting
        shutil.rmtree(path, ignore_errors=True)


class WorkerMetrics:
    """The series, connected to Celery's signals in the process that imports the app (pool
    processes inherit the connections when they fork)."""

    def __init__(self) -> None:
        from prometheus_client import Counter, Histogram

        # No registry: in multiprocess mode the values live in the directory's files, and the
        # server's registry reads those.
        self.received = Counter(
            "tubewatch_worker_tasks_received",
            "Task messages this worker received, by task name",
            ("task",),
            registry=None,
        )
        self.finished = Counter(
            "tubewatch_worker_tasks",
            "Tasks this worker finished, by task name and outcome (success, failure, retry, "
            "ignored, rejected; time_limit and worker_lost: its pool process was killed or died)",
            ("task", "outcome"),
            registry=None,
        )
        self.duration = Histogram(
            "tubewatch_worker_task_duration_seconds",
            "How long tasks ran in a pool process, by task name and outcome",
            ("task", "outcome"),
            buckets=DURATION_BUCKETS_S,
            registry=None,
        )
        self._started: dict[str, float] = {}  # by task id, in the pool process running it

    def connect(self) -> None:
        from celery import signals

        signals.task_received.connect(self._on_received, weak=False)
        signals.task_prerun.connect(self._on_prerun, weak=False)
        signals.task_postrun.connect(self._on_postrun, weak=False)
        signals.task_failure.connect(self._on_failure, weak=False)

    def _on_received(self, request: Any = None, **_: Any) -> None:
        self.received.labels(str(getattr(request, "name", None) or "unknown")).inc()

    def _on_prerun(self, task_id: str = "", **_: Any) -> None:
        self._started[task_id] = time.perf_counter()

    def _on_postrun(
        self, task_id: str = "", task: Any = None, state: str | None = None, **_: Any
    ) -> None:
        name, outcome = _task_name(task), (state or "unknown").lower()
        self.finished.labels(name, outcome).inc()
        started = self._started.pop(task_id, None)
        if started is not None:
            self.duration.labels(name, outcome).observe(time.perf_counter() - started)

    def _on_failure(
        self, sender: Any = None, exception: BaseException | None = None, **_: Any
    ) -> None:
        outcome = KILLED.get(type(exception).__name__)
        if outcome is not None:  # other failures reach task_postrun in the pool process
            self.finished.labels(_task_name(sender), outcome).inc()


def _task_name(task: Any) -> str:
    return str(getattr(task, "name", None) or "unknown")


def serve(settings: Settings) -> None:
    """Serve the summed values of every process of this worker (its main process calls this
    when the worker is ready); a port in use is logged, the worker works on without it."""
    from prometheus_client import CollectorRegistry, multiprocess, start_http_server

    assert settings.worker_metrics_port is not None
    registry = CollectorRegistry()
    multiprocess.MultiProcessCollector(registry)  # type: ignore[no-untyped-call]
    try:
        start_http_server(
            settings.worker_metrics_port, addr=settings.worker_metrics_host, registry=registry
        )
    except OSError as err:
        log.error("worker metrics not served on port %s: %s", settings.worker_metrics_port, err)
        return
    log.info(
        "worker metrics on http://%s:%s/metrics",
        settings.worker_metrics_host,
        settings.worker_metrics_port,
    )
