"""The auth matrix, generated from the OpenAPI schema: every operation x every kind of caller.

The roles each operation admits are written down here, independently of the code; the schema
says which operations exist. An operation missing from the table, or in the table but not in
the schema, fails the test: a new route cannot slip in without its roles being stated.
Callers: none, a malformed token, an unknown token, a revoked token (each must get 401 on every
operation with a role), and a live token of each role (403 exactly where the table says).
"""

from __future__ import annotations

import re
from typing import Any

import pytest
from fastapi.testclient import TestClient

from tests.backend.stack import Stack, auth

ANY, OPERATOR, MOVER, ADMIN = "any", "operator", "mover", "admin"
PUBLIC, TICKET = "public", "ticket"

ROLES: dict[str, str] = {
    "GET /api/v1/health": PUBLIC,
    "GET /api/v1/health/live": PUBLIC,
    "GET /api/v1/health/ready": PUBLIC,
    "GET /metrics": PUBLIC,
    "GET /api/v1/auth/me": ANY,
    "POST /api/v1/tokens": ADMIN,
    "GET /api/v1/tokens": ADMIN,
    "DELETE /api/v1/tokens/{token_id}": ADMIN,
    "POST /api/v1/movers": ADMIN,
    "GET /api/v1/movers": OPERATOR,
    "GET /api/v1/movers/{mover_id}": OPERATOR,
    "PATCH /api/v1/movers/{mover_id}": ADMIN,
    "POST /api/v1/tubes": ADMIN,
    "GET /api/v1/tubes": OPERATOR,
    "GET /api/v1/tubes/{tube_id}": OPERATOR,
    "POST /api/v1/tubes/{tube_id}/segments": ADMIN,
    "GET /api/v1/tubes/{tube_id}/segments": OPERATOR,
    "GET /api/v1/segments/{segment_id}": OPERATOR,
    "PUT /api/v1/segments/{segment_id}/reference": ADMIN,
    "POST /api/v1/segments/{segment_id}/scans": MOVER,
    "GET /api/v1/segments/{segment_id}/scans": OPERATOR,
    "POST /api/v1/segments/{segment_id}/comparisons": OPERATOR,
    "GET /api/v1/segments/{segment_id}/comparisons": OPERATOR,
    "GET /api/v1/segments/{segment_id}/anomalies": OPERATOR,
    "GET /api/v1/segments/{segment_id}/tube": OPERATOR,
    "GET /api/v1/scans/{scan_id}": OPERATOR,
    "GET /api/v1/scans/{scan_id}/file": OPERATOR,
    "GET /api/v1/comparisons/{comparison_id}": OPERATOR,
    "GET /api/v1/comparisons/{comparison_id}/anomalies": OPERATOR,
    "GET /api/v1/comparisons/{comparison_id}/artefacts/{name}": OPERATOR,
    "GET /api/v1/comparisons/{comparison_id}/viewer.npz": OPERATOR,
    "GET /api/v1/anomalies/{anomaly_id}": OPERATOR,
    "PATCH /api/v1/anomalies/{anomaly_id}": OPERATOR,
    "POST /api/v1/comparisons/{comparison_id}/viewer-link": OPERATOR,
    "GET /api/v1/viewer/session": TICKET,
    "GET /api/v1/viewer/viewer.npz": TICKET,
    "GET /api/v1/comparisons/{comparison_id}/deviation-profile": OPERATOR,
    "GET /api/v1/comparisons/{comparison_id}/tube-profile": OPERATOR,
    "GET /api/v1/comparisons/{comparison_id}/report.csv": OPERATOR,
    "GET /api/v1/comparisons/{comparison_id}/report.pdf": OPERATOR,
    "POST /api/v1/tubes/{tube_id}/runs": MOVER,
    "GET /api/v1/runs": OPERATOR,
    "GET /api/v1/runs/{run_id}": OPERATOR,
    "GET /api/v1/alarms": OPERATOR,
    "GET /api/v1/alarms/{alarm_id}": OPERATOR,
    "POST /api/v1/alarms/{alarm_id}/acknowledge": OPERATOR,
    "PUT /api/v1/tubes/{tube_id}/alarm-rule": ADMIN,
    "PUT /api/v1/segments/{segment_id}/alarm-rule": ADMIN,
    "GET /api/v1/tubes/{tube_id}/alarm-rules": OPERATOR,
    "POST /api/v1/webhooks": ADMIN,
    "GET /api/v1/webhooks": ADMIN,
    "GET /api/v1/webhooks/{endpoint_id}": ADMIN,
    "PATCH /api/v1/webhooks/{endpoint_id}": ADMIN,
    "DELETE /api/v1/webhooks/{endpoint_id}": ADMIN,
    "GET /api/v1/webhooks/{endpoint_id}/deliveries": ADMIN,
    "POST /api/v1/webhooks/{endpoint_id}/deliveries/{delivery_id}/replay": ADMIN,
    "GET /api/v1/comparisons/{comparison_id}/export.{fmt}": OPERATOR,
    "GET /api/v1/runs/{run_id}/export.mcap": OPERATOR,
    "GET /api/v1/tubes/{tube_id}/overview": OPERATOR,
    "GET /api/v1/segments/{segment_id}/tracks": OPERATOR,
    "GET /api/v1/tracks/{track_id}": OPERATOR,
    "GET /api/v1/segments/{segment_id}/geometry-history": OPERATOR,
    "GET /api/v1/segments/{segment_id}/reference-history": OPERATOR,
    "POST /api/v1/segments/{segment_id}/rebaseline": ADMIN,
}


def allowed(rule: str, role: str) -> bool:
    return rule in (ANY, role) or role == "admin"


def _operations(client: TestClient) -> list[tuple[str, str, dict[str, Any]]]:
    schema = client.get("/openapi.json").json()
    return [
        (method.upper(), path, op)
        for path, ops in schema["paths"].items()
        for method, op in ops.items()
    ]


def _concrete(path: str) -> str:
    """Ids that exist nowhere (the role is checked before the row is looked up)."""
    path = path.replace("{run_id}", "no-such-run").replace("{name}", "viewer")
    path = path.replace("{fmt}", "las")
    return re.sub(r"\{[a-z_]+_id\}", "987654321", path)


def _body(op: dict[str, Any]) -> dict[str, Any]:
    content = op.get("requestBody", {}).get("content", {})
    if "multipart/form-data" in content:
        return {"files": {"file": ("a.pcd", b"x", "application/octet-stream")}}
    if "application/json" in content:
        return {"json": {}}
    return {}


@pytest.fixture(scope="module")
def revoked(client: TestClient, tokens: dict[str, str], stack: Stack) -> str:
    secret = stack.token("operator", "to be revoked")
    me = client.get("/api/v1/auth/me", headers=auth(secret)).json()
    r = client.delete(f"/api/v1/tokens/{me['id']}", headers=auth(tokens["admin"]))
    assert r.status_code == 200, r.text
    return secret


def test_the_table_names_every_operation_of_the_schema(client: TestClient) -> None:
    found = {f"{m} {p}" for m, p, _ in _operations(client)}
    assert found - set(ROLES) == set(), "operations without stated roles"
    assert set(ROLES) - found == set(), "stated roles of operations that are gone"


def test_every_operation_refuses_callers_without_a_live_token(
    client: TestClient, revoked: str
) -> None:
    callers = {
        "none": {},
        "not bearer": {"Authorization": "Basic dXNlcjpwYXNz"},
        "malformed": auth("nonsense"),
        "unknown": auth("tw_" + "A" * 43),
        "revoked": auth(revoked),
    }
    checked = 0
    for method, path, op in _operations(client):
        rule = ROLES[f"{method} {path}"]
        if rule == PUBLIC:
            continue
        for name, headers in callers.items():
            r = client.request(method, _concrete(path), headers=headers, **_body(op))
            assert r.status_code == 401, (name, method, path, r.status_code, r.text[:300])
            assert r.headers["content-type"].startswith("application/problem+json")
            if rule != TICKET:
                assert r.headers.get("www-authenticate") == "Bearer", (method, path)
            checked += 1
    assert checked >= 50 * len(callers)


def test_each_role_gets_exactly_the_operations_the_table_gives_it(
    client: TestClient, tokens: dict[str, str]
) -> None:
    for method, path, op in _operations(client):
        rule = ROLES[f"{method} {path}"]
        for role in ("mover", "operator", "admin"):
            r = client.request(method, _concrete(path), headers=auth(tokens[role]), **_body(op))
            assert r.status_code != 500, (role, method, path, r.text[:300])
            if rule in (PUBLIC,):
                assert r.status_code in (200, 503), (role, method, path, r.status_code)
            elif rule == TICKET:
                assert r.status_code == 401, (role, method, path)  # a token is not a ticket
            elif allowed(rule, role):
                assert r.status_code not in (401, 403), (role, method, path, r.text[:300])
            else:
                assert r.status_code == 403, (role, method, path, r.status_code, r.text[:300])
                body = r.json()
                wrong_role = body["type"] == "urn:tubewatch:problem:wrong-role"
                assert wrong_role, (role, method, path, body)
                assert f"the token is {role}" in body["detail"]
