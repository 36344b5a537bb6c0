"""``python -m worker [celery worker options]``: a worker on this deployment's queue."""

from __future__ import annotations

import sys

from worker.app import app, settings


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


if __name__ == "__main__":
    main(sys.argv[1:])
