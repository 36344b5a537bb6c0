"""Prestart step of a deployment: wait for the database, then ``alembic upgrade head``.

Run once before the API and workers start (the ``prestart`` service of docker-compose.yml):
``python -m backend.prestart``.
"""

from __future__ import annotations

import sys

from backend.core.db import make_engine, migrate, wait_for_database
from backend.core.settings import Settings


def main() -> int:
    settings = Settings()
    engine = make_engine(settings)
    try:
        wait_for_database(engine, timeout_s=120.0)
    finally:
        engine.dispose()
    migrate(settings)
    print("database ready and migrated to head", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
