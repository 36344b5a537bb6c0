"""``python -m worker [celery worker options]``: a worker on this deployment's queue."""

from __future__ import annotations

import sys

from worker.app import app, settings


def main(argv: list[str]) -> None:
    args = ["worker", "--loglevel", "INFO", "--queues", settings.queue_name]
    if not settings.uses_redis:
        # Broadcast (mingle, gossip, heartbeat events) needs fanout, which the SQLite broker
        # lacks; on Redis they stay on, so Flower and Celery exporters see the workers.
        args += ["--without-mingle", "--without-gossip", "--without-heartbeat"]
    app.worker_main(args + argv)


if __name__ == "__main__":
    main(sys.argv[1:])
