"""Per-process resources of a worker: settings, the database and the file store.

Created lazily in the process that uses them: a prefork child must not reuse connections its
parent opened before the fork.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import sqlalchemy as sa
from sqlalchemy.orm import Session, sessionmaker

from backend.db import make_engine, make_sessionmaker
from backend.settings import Settings, get_settings
from backend.storage import Storage


@dataclass
class WorkerContext:
    settings: Settings
    engine: sa.Engine
    sessions: sessionmaker[Session]
    storage: Storage

    @classmethod
    def create(cls, settings: Settings) -> WorkerContext:
        engine = make_engine(settings)
        return cls(settings, engine, make_sessionmaker(engine), Storage(settings.data_path))

    def close(self) -> None:
        self.engine.dispose()


_contexts: dict[int, WorkerContext] = {}


def current_context() -> WorkerContext:
    """This process's context (one per pid, built from the environment's settings)."""
    pid = os.getpid()
    if pid not in _contexts:
        for inherited in _contexts.values():
            # A parent's connections must be neither used nor closed here (closing would
            # end the parent's session on the server): forget them.
            inherited.engine.dispose(close=False)
        _contexts.clear()
        _contexts[pid] = WorkerContext.create(get_settings())
    return _contexts[pid]
