"""Every route checks its role: 401 without or with a bad token, 403 for the wrong role."""

from __future__ import annotations

import subprocess
import sys

import pytest
from fastapi.testclient import TestClient

from backend.core.security import hash_token
from backend.models import ApiToken
from tests.backend.scenes import tube_scan
from tests.backend.stack import ROOT, Stack, auth, cloud_bytes, make_segment, upload

ALL = ("mover", "operator", "admin")


@pytest.fixture(scope="module")
def world(client: TestClient, tokens: dict[str, str]) -> dict[str, int]:
    """A segment with a reference scan, for routes that need real ids."""
    seg = make_segment(client, tokens["admin"])
    r = upload(client, tokens["mover"], seg["id"], cloud_bytes(tube_scan(seed=11, length_m=1.0)))
    assert r.status_code == 201, r.text
    return {"tube": seg["tube_id"], "segment": seg["id"], "scan": r.json()["id"]}


def routes(w: dict[str, int]) -> list[tuple[str, str, tuple[str, ...], dict]]:
    """(method, path, roles allowed besides admin, request kwargs)."""
    seg, scan, tube = w["segment"], w["scan"], w["tube"]
    return [
        ("get", "/api/v1/auth/me", ALL, {}),
        ("get", "/api/v1/tubes", ("operator",), {}),
        ("post", "/api/v1/tubes", (), {"json": {"name": "x"}}),
        ("get", f"/api/v1/tubes/{tube}", ("operator",), {}),
        ("get", f"/api/v1/tubes/{tube}/segments", ("operator",), {}),
        ("post", f"/api/v1/tubes/{tube}/segments", (), {"json": {"name": "s"}}),
        ("get", f"/api/v1/segments/{seg}", ("operator",), {}),
        ("put", f"/api/v1/segments/{seg}/reference", (), {"json": {"scan_id": scan}}),
        ("get", f"/api/v1/segments/{seg}/scans", ("operator",), {}),
        ("post", f"/api/v1/segments/{seg}/scans", ("mover",), {"content": b""}),
        ("get", f"/api/v1/segments/{seg}/comparisons", ("operator",), {}),
        ("post", f"/api/v1/segments/{seg}/comparisons", ("operator",), {"json": {}}),
        ("get", f"/api/v1/segments/{seg}/anomalies", ("operator",), {}),
        ("get", f"/api/v1/segments/{seg}/tube", ("operator",), {}),
        ("get", f"/api/v1/scans/{scan}", ("operator",), {}),
        ("get", f"/api/v1/scans/{scan}/file", ("operator",), {}),
        ("get", "/api/v1/comparisons/1", ("operator",), {}),
        ("get", "/api/v1/comparisons/1/anomalies", ("operator",), {}),
        ("get", "/api/v1/comparisons/1/viewer.npz", ("operator",), {}),
        ("get", "/api/v1/comparisons/1/artefacts/tube", ("operator",), {}),
        ("get", "/api/v1/anomalies/1", ("operator",), {}),
        ("patch", "/api/v1/anomalies/1", ("operator",), {"json": {"status": "resolved"}}),
        ("get", "/api/v1/tokens", (), {}),
        ("post", "/api/v1/tokens", (), {"json": {"role": "mover"}}),
        ("delete", "/api/v1/tokens/999999", (), {}),
    ]


def test_every_route_refuses_a_missing_or_unknown_token(
    client: TestClient, world: dict[str, int]
) -> None:
    for method, path, _, kwargs in routes(world):
        for headers in (
            {},
            auth("tw_not-a-real-token"),
            auth("nonsense"),
            {"Authorization": "Basic x"},
        ):
            r = client.request(method, path, headers=headers, **kwargs)
            assert r.status_code == 401, (method, path, headers, r.status_code, r.text)
            assert r.headers.get("www-authenticate") == "Bearer"


def test_each_role_is_allowed_exactly_its_routes(
    client: TestClient, tokens: dict[str, str], world: dict[str, int]
) -> None:
    for method, path, allowed, kwargs in routes(world):
        for role in ALL:
            r = client.request(method, path, headers=auth(tokens[role]), **kwargs)
            if role == "admin" or role in allowed:
                assert r.status_code not in (401, 403), (role, method, path, r.text)
            else:
                assert r.status_code == 403, (role, method, path, r.status_code, r.text)
                assert f"the token is {role}" in r.json()["detail"]


def test_revoked_token_is_refused_and_tokens_are_stored_hashed(
    client: TestClient, stack: Stack, tokens: dict[str, str]
) -> None:
    admin = auth(tokens["admin"])
    made = client.post("/api/v1/tokens", headers=admin, json={"role": "operator", "name": "ops"})
    assert made.status_code == 201, made.text
    secret = made.json()["token"]
    assert secret.startswith("tw_") and len(secret) > 40
    assert client.get("/api/v1/auth/me", headers=auth(secret)).json()["role"] == "operator"
    # Only the sha256 is in the database, never the secret.
    assert stack.count(ApiToken, ApiToken.token_hash == hash_token(secret)) == 1
    engine = stack.engine()
    with engine.connect() as conn:
        dump = repr(conn.exec_driver_sql("SELECT * FROM api_tokens").fetchall())
    engine.dispose()
    assert secret not in dump
    listed = client.get("/api/v1/tokens", headers=admin).json()
    assert all("token" not in t for t in listed["data"])
    revoked = client.delete(f"/api/v1/tokens/{made.json()['id']}", headers=admin)
    assert revoked.status_code == 200 and revoked.json()["revoked_at"] is not None
    r = client.get("/api/v1/auth/me", headers=auth(secret))
    assert r.status_code == 401 and "revoked" in r.json()["detail"]


def test_token_create_command_prints_a_working_token(client: TestClient, stack: Stack) -> None:
    out = subprocess.run(
        [sys.executable, "-m", "backend.cli", "token", "create", "--role", "admin"],
        env=stack.env,
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    secret = out.stdout.strip().splitlines()[-1]
    me = client.get("/api/v1/auth/me", headers=auth(secret))
    assert me.status_code == 200 and me.json()["role"] == "admin"
    bad = subprocess.run(
        [sys.executable, "-m", "backend.cli", "token", "create", "--role", "root"],
        env=stack.env,
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert bad.returncode == 2 and "invalid choice: 'root'" in bad.stderr
