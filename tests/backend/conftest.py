"""Service fixtures for tests/backend: each test runs against both stacks.

``stack`` is parametrised: ``embedded`` (SQLite + local broker under a temp data dir) and
``postgres`` (a fresh PostgreSQL database and Redis key prefix; skipped with a message when
DATABASE_URL / REDIS_URL are unset). No worker runs here; tests/worker has those.
"""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from fastapi.testclient import TestClient

from backend.api.app import create_app
from tests.backend.stack import MODES, Stack, make_stack


@pytest.fixture(scope="session", params=MODES)
def stack(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[Stack]:
    with make_stack(request.param, tmp_path_factory.mktemp(f"backend-{request.param}")) as s:
        yield s


@pytest.fixture(scope="session")
def client(stack: Stack) -> Iterator[TestClient]:
    with TestClient(create_app(stack.settings)) as c:
        yield c


@pytest.fixture(scope="session")
def tokens(stack: Stack) -> dict[str, str]:
    """One token per role (made the way `tubewatch token create` makes them)."""
    return {role: stack.token(role) for role in ("mover", "operator", "admin")}
