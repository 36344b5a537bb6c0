"""Fixtures for the worker tests: a stack per mode with a real Celery worker process.

``embedded``: SQLite + the local SQLite broker; ``postgres``: a fresh PostgreSQL database and
Redis (skipped with a message when DATABASE_URL / REDIS_URL are unset).
"""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from fastapi.testclient import TestClient

from backend.api.app import create_app
from tests.backend.stack import MODES, Stack, WorkerProcess, make_stack, start_worker


@pytest.fixture(scope="session", params=MODES)
def stack(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[Stack]:
    with make_stack(request.param, tmp_path_factory.mktemp(f"worker-{request.param}")) as s:
        yield s


@pytest.fixture(scope="session")
def worker(stack: Stack) -> Iterator[WorkerProcess]:
    w = start_worker(stack)
    yield w
    w.stop()


@pytest.fixture(scope="session")
def client(stack: Stack, worker: WorkerProcess) -> Iterator[TestClient]:
    with TestClient(create_app(stack.settings)) as c:
        yield c


@pytest.fixture(scope="session")
def tokens(stack: Stack) -> dict[str, str]:
    return {role: stack.token(role) for role in ("mover", "operator", "admin")}
