"""What one API process holds: settings, the database, the file store and the task producer."""

from __future__ import annotations

from dataclasses import dataclass

import sqlalchemy as sa
from celery import Celery
from sqlalchemy.orm import Session, sessionmaker

from backend.broker import make_celery
from backend.db import make_engine, make_sessionmaker
from backend.settings import Settings
from backend.storage import Storage


@dataclass
class ServiceContext:
    settings: Settings
    engine: sa.Engine
    sessions: sessionmaker[Session]
    storage: Storage
    celery: Celery

    @classmethod
    def create(cls, settings: Settings) -> ServiceContext:
        engine = make_engine(settings)
        return cls(
            settings=settings,
            engine=engine,
            sessions=make_sessionmaker(engine),
            storage=Storage(settings.data_path),
            celery=make_celery(settings, main="tubewatch-api"),
        )

    def close(self) -> None:
        self.engine.dispose()
