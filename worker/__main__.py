"""``python -m worker [celery worker options]``: a worker on this deployment's queue."""

from __future__ import annotations

import logging
import os
import sys
import time
from typing import Any

from celery import signals
from celery.platforms import EX_FAILURE

from worker.app import app, settings

log = logging.getLogger("worker")

RESTART_DELAY_S = 2.0
"""Pause before a worker that stopped on its own starts again (a broker still coming back)."""

_asked_to_stop: list[bool] = []
_controller: list[Any] = []


def _on_init(sender: Any = None, **_: Any) -> None:
    _controller.append(sender)  # Celery's WorkController: its exitcode says how it ended


def _on_shutting_down(**_: Any) -> None:
    """SIGTERM, SIGINT or SIGQUIT: a stop someone asked for."""
    _asked_to_stop.append(True)


signals.worker_init.connect(_on_init, weak=False)
signals.worker_shutting_down.connect(_on_shutting_down, weak=False)


def stopped_on_its_own() -> bool:
    """Celery ended on an "Unrecoverable error" (exit code 1), not on a signal or a remote
    shutdown command."""
    return not _asked_to_stop and bool(_controller) and _controller[-1].exitcode == EX_FAILURE


def main(argv: list[str]) -> None:
    args = ["worker", "--loglevel", "INFO", "--queues", settings.queue_name]
    # Gossip and mingle stay off everywhere: with them on, a worker on Redis could stop working
    # after Redis restarted (gossip's restart fails on a closed channel: kombu issue 582; seen
    # here as "'NoneType' object has no attribute 'hostname'" in the restart fault test).
    args += ["--without-mingle", "--without-gossip"]
    if not settings.uses_redis:
        # Heartbeat events need fanout, which the SQLite broker lacks; on Redis they stay on
        # (with task events), so Flower and Celery exporters see the workers.
        args += ["--without-heartbeat"]
    app.worker_main(args + argv)
    if stopped_on_its_own():
        # Celery stopped without being asked: an "Unrecoverable error". Seen here when Redis
        # restarted while the worker held unacknowledged messages: closing the lost connection
        # restores them through a connection already torn down (kombu, "'NoneType' object has no
        # attribute 'hostname'" in restore_unacked). The jobs are safe (acks late, the database
        # says what is done); the worker must come back, as a supervisor would restart it. The
        # same process (pid) starts afresh, so whoever stops it by pid still can.
        log.error("the worker stopped on its own; starting it again in %g s", RESTART_DELAY_S)
        time.sleep(RESTART_DELAY_S)
        os.execv(sys.executable, [sys.executable, "-m", "worker", *argv])


if __name__ == "__main__":
    main(sys.argv[1:])
