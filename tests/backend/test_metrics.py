"""GET /metrics: requests counted and timed under their route template, never the raw path;
the comparisons' queue and durations as the database holds them."""

from __future__ import annotations

import re
from datetime import timedelta

import pytest
import sqlalchemy as sa
from fastapi.testclient import TestClient

from backend.models import Comparison, utcnow
from tests.backend.scenes import tube_scan
from tests.backend.stack import Stack, auth, cloud_bytes, make_segment, upload

REFERENCE, LATER = (cloud_bytes(tube_scan(seed=seed)) for seed in (1, 2))


def _value(text: str, name: str, **labels: str) -> float:
    want = ",".join(f'{k}="{v}"' for k, v in labels.items())
    braces = re.escape(f"{{{want}}}") if labels else ""
    found = re.search(rf"^{re.escape(name)}{braces} (\S+)$", text, re.M)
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


def test_the_queue_and_comparison_durations_are_read_from_the_database(
    client: TestClient, tokens: dict[str, str], stack: Stack
) -> None:
    # No worker runs in tests/backend: an uploaded comparison stays queued.
    seg = make_segment(client, tokens["admin"], start=700.0, end=750.0)
    assert upload(client, tokens["mover"], seg["id"], REFERENCE).status_code == 201
    r = upload(client, tokens["mover"], seg["id"], LATER, kind="comparison")
    assert r.status_code == 201 and r.json()["comparison"], r.text
    job = r.json()["comparison"]["id"]
    hour_ago = utcnow() - timedelta(hours=1)
    _update(stack, job, created_at=hour_ago)
    before = client.get("/metrics").text
    assert _value(before, "tubewatch_comparisons", status="queued") >= 1
    assert _value(before, "tubewatch_comparison_oldest_queued_seconds") >= 3600
    # The job as a worker leaves it when it fails after 42 s.
    _update(
        stack,
        job,
        status="failed",
        started_at=hour_ago,
        finished_at=hour_ago + timedelta(seconds=42),
    )
    after = client.get("/metrics").text
    assert _value(after, "tubewatch_comparison_oldest_queued_seconds") < 3600
    name = "tubewatch_comparison_duration_seconds"
    for suffix, grown in (("_count", 1.0), ("_sum", 42.0)):
        was = _value(before, name + suffix, status="failed")
        assert _value(after, name + suffix, status="failed") == pytest.approx(was + grown)


def _update(stack: Stack, comparison_id: int, **values: object) -> None:
    engine = stack.engine()
    with engine.begin() as conn:
        conn.execute(sa.update(Comparison).where(Comparison.id == comparison_id).values(**values))
    engine.dispose()


def test_deliveries_are_read_from_the_outbox(client: TestClient, stack: Stack) -> None:
    # No worker runs in tests/backend: the rows are what a worker would have left.
    from backend.alarms.models import WebhookAttempt, WebhookEndpoint, WebhookMessage

    hour_ago = utcnow() - timedelta(hours=1)
    engine = stack.engine()
    with engine.begin() as conn:
        endpoint = conn.execute(
            sa.insert(WebhookEndpoint)
            .values(url="https://control.example/hook", secret="s" * 32, events=["alarm.raised"])
            .returning(WebhookEndpoint.id)
        ).scalar_one()
        rows = {"pending": (None, 0), "delivered": (hour_ago + timedelta(seconds=12), 2)}
        for status, (delivered_at, attempts) in rows.items():
            message = conn.execute(
                sa.insert(WebhookMessage)
                .values(
                    msg_id=f"msg_{status}_{endpoint}", endpoint_id=endpoint,
                    event_type="alarm.raised", occurred_at=hour_ago, data={}, status=status,
                    attempts=attempts, next_attempt_at=hour_ago, delivered_at=delivered_at,
                )
                .returning(WebhookMessage.id)
            ).scalar_one()  # fmt: skip
            for number, outcome in enumerate(("retry", "delivered")[:attempts], 1):
                conn.execute(
                    sa.insert(WebhookAttempt).values(
                        message_id=message, endpoint_id=endpoint, number=number,
                        outcome=outcome, attempted_at=hour_ago, duration_s=0.1,
                    )
                )  # fmt: skip
    engine.dispose()
    text = client.get("/metrics").text
    ep = str(endpoint)
    for status in ("pending", "delivered"):
        assert _value(text, "tubewatch_webhook_messages", endpoint=ep, status=status) == 1
    for outcome in ("retry", "delivered"):
        assert _value(text, "tubewatch_webhook_attempts_total", endpoint=ep, outcome=outcome) == 1
    assert _value(text, "tubewatch_webhook_oldest_pending_seconds") >= 3600
    # Delivered 12 s after its event: outside the 5 s bucket, inside the 15 s one.
    name = "tubewatch_webhook_delivery_latency_seconds"
    buckets = {le: _value(text, name + "_bucket", event_type="alarm.raised", le=le) for le in
               ("5.0", "15.0", "+Inf")}  # fmt: skip
    assert buckets["15.0"] - buckets["5.0"] >= 1 and buckets["+Inf"] >= buckets["15.0"]
    assert _value(text, name + "_sum", event_type="alarm.raised") >= 12
