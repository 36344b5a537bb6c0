"""The worker process's :class:`backend.core.context.ServiceContext`, one per process.

Created lazily in the process that uses it: a prefork child must not reuse connections its
parent opened before the fork.
"""

from __future__ import annotations

import os

from backend.core.context import ServiceContext
from backend.core.settings import get_settings

_contexts: dict[int, ServiceContext] = {}


def current_context() -> ServiceContext:
    """This process's context (one per pid, built from the environment's settings)."""
    pid = os.getpid()
    if pid not in _contexts:
        for inherited in _contexts.values():
            # A parent's connections must be neither used nor closed here (closing would
            # end the parent's session on the server): forget them.
            inherited.engine.dispose(close=False)
        _contexts.clear()
        _contexts[pid] = ServiceContext.create(get_settings())
    return _contexts[pid]
