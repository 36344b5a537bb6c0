"""What one process of the service holds: settings, the database, the store (local or S3) and,
when it sends tasks, a Celery producer. The API builds one at start-up; each worker process
builds its own (``worker.context.current_context``) and never touches ``celery``."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import sqlalchemy as sa
from celery import Celery
from sqlalchemy.orm import Session, sessionmaker

from backend.core.broker import make_celery
from backend.core.db import make_engine, make_sessionmaker
from backend.core.settings import Settings
from backend.core.storage import Storage, open_storage
from backend.core.throttle import Limiter


@dataclass
class ServiceContext:
    settings: Settings
    engine: sa.Engine
    sessions: sessionmaker[Session]
    storage: Storage

    @classmethod
    def create(cls, settings: Settings) -> ServiceContext:
        engine = make_engine(settings)
        return cls(settings, engine, make_sessionmaker(engine), open_storage(settings))

    @cached_property
    def celery(self) -> Celery:
        """The task producer (made on first use: a worker process needs none)."""
        return make_celery(self.settings, main="tubewatch-api")

    @cached_property
    def limiter(self) -> Limiter:
        """Rate-limit counters, shared through Redis when the deployment has one."""
        return Limiter(self.settings.redis_url, self.settings.redis_key_prefix)

    def close(self) -> None:
        if "limiter" in self.__dict__:
            self.limiter.close()
        self.engine.dispose()
