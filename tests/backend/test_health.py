"""Liveness and readiness: who learns what, and 503 while a dependency is down (both stacks)."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from fastapi.testclient import TestClient

from backend.api.app import create_app
from backend.core.db import migrate
from backend.core.settings import Settings
from tests.backend.stack import Stack, auth


def test_liveness_asks_nothing_and_says_only_alive(client: TestClient) -> None:
    r = client.get("/api/v1/health/live")
    assert r.status_code == 200 and r.json() == {"status": "alive"}


def test_readiness_tells_anyone_ready_and_only_an_admin_why(
    client: TestClient, tokens: dict[str, str], stack: Stack
) -> None:
    for headers in ({}, auth(tokens["operator"]), auth(tokens["mover"]), auth("tw_" + "A" * 43)):
        r = client.get("/api/v1/health/ready", headers=headers)
        assert r.status_code == 200 and r.json() == {"status": "ready"}, (headers, r.text)
    r = client.get("/api/v1/health/ready", headers=auth(tokens["admin"]))
    assert r.status_code == 200, r.text
    details = r.json()["details"]
    assert r.json()["status"] == "ready" and details["status"] == "ok"
    assert details["mode"] == ("embedded" if stack.mode == "embedded" else "distributed")
    assert details["database"] == "ok" and details["migrations"] == "at head"
    assert details["workers"] == 0 and details["version"]
    assert details["storage"] == "ok (local directory)"  # S3's: tests/backend/test_s3_storage.py
    if stack.mode == "postgres":
        assert details["broker"] == "ok (redis)"
    # The older route: the same checks, flat beside the status as before, for an admin only.
    r = client.get("/api/v1/health", headers=auth(tokens["admin"]))
    assert r.status_code == 200 and r.json() == details, r.text


def test_the_older_health_route_tells_anyone_else_the_status_only(
    client: TestClient, tokens: dict[str, str]
) -> None:
    for headers in ({}, auth(tokens["operator"]), auth(tokens["mover"]), auth("tw_" + "A" * 43)):
        r = client.get("/api/v1/health", headers=headers)
        assert r.status_code == 200 and r.json() == {"status": "ok"}, (headers, r.text)


@pytest.fixture(scope="module")
def unreachable_broker(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    """A migrated SQLite database and a Redis broker on a port nothing listens on."""
    settings = Settings(
        data_dir=tmp_path_factory.mktemp("no-broker"), redis_url="redis://127.0.0.1:1/0"
    )
    migrate(settings)
    with TestClient(create_app(settings)) as c:
        yield c


def test_readiness_is_503_while_the_broker_is_unreachable_and_liveness_still_200(
    unreachable_broker: TestClient,
) -> None:
    r = unreachable_broker.get("/api/v1/health/ready")
    assert r.status_code == 503 and r.json() == {"status": "not ready"}, r.text
    r = unreachable_broker.get("/api/v1/health")
    assert r.status_code == 503 and r.json() == {"status": "degraded"}, r.text
    assert unreachable_broker.get("/api/v1/health/live").status_code == 200
