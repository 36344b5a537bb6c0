"""GET /metrics: requests counted and timed under their route template, never the raw path."""

from __future__ import annotations

import re

from fastapi.testclient import TestClient

from tests.backend.stack import auth


def _value(text: str, name: str, **labels: str) -> float:
    want = ",".join(f'{k}="{v}"' for k, v in labels.items())
    found = re.search(rf"^{re.escape(name)}\{{{re.escape(want)}\}} (\S+)$", text, re.M)
    return float(found.group(1)) if found else 0.0


def test_requests_are_counted_by_route_template(client: TestClient, tokens: dict[str, str]) -> None:
    name = "tubewatch_http_requests_total"
    before = client.get("/metrics").text
    route = "/api/v1/tubes/{tube_id}"
    for ident in (987654, 987655):
        assert (
            client.get(f"/api/v1/tubes/{ident}", headers=auth(tokens["operator"])).status_code
            == 404
        )
    client.get("/no/such/path/42")
    after = client.get("/metrics")
    assert after.status_code == 200 and after.headers["content-type"].startswith("text/plain")
    text = after.text
    assert _value(text, name, method="GET", route=route, status="404") == (
        _value(before, name, method="GET", route=route, status="404") + 2
    )
    assert _value(text, name, method="GET", route="unmatched", status="404") >= 1
    assert "/api/v1/tubes/987654" not in text and "/no/such/path" not in text
    count = "tubewatch_http_request_duration_seconds_count"
    assert _value(text, count, method="GET", route=route) >= 2
    assert re.search(r'^tubewatch_comparisons\{status="\w+"\} \d', text, re.M) or (
        "# TYPE tubewatch_comparisons gauge" in text
    )
