"""Alarms and webhook delivery through a real worker process, to a real receiver on loopback.

On SQLite + the local broker and on PostgreSQL + Redis: a comparison raises an alarm, the
outbox rows written with it reach receivers that answer 200, 500, time out, 429 with
Retry-After and 410; signatures verify; repeats of a message share its webhook-id; the 410
endpoint is disabled and gets nothing more; the next clean comparison clears the alarm; a worker
killed during a delivery loses nothing. Backoff is shortened by settings, so nothing sleeps long.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import sqlalchemy as sa
from fastapi.testclient import TestClient
from prometheus_client.parser import text_string_to_metric_families

from backend.alarms.models import WebhookMessage
from backend.alarms.rules import Thresholds, anomaly_level
from backend.alarms.webhooks import generate_secret, verify
from backend.api.app import create_app
from backend.models import Anomaly
from tests.backend.receiver import Hit, Receiver, with_webhook_settings
from tests.backend.scenes import tube_scan
from tests.backend.stack import (
    MODES,
    Stack,
    WorkerProcess,
    auth,
    cloud_bytes,
    make_segment,
    make_stack,
    start_worker,
    upload,
    wait_for_comparison,
)

REFERENCE = cloud_bytes(tube_scan(seed=1))
CHANGED = cloud_bytes(tube_scan(seed=2, changed=True, offset_m=(0.02, 0.01, -0.005)))
UNCHANGED = cloud_bytes(tube_scan(seed=3, offset_m=(-0.01, 0.005, 0.0)))
WEBHOOK_SETTINGS: dict[str, Any] = dict(
    webhook_allowed_hosts="127.0.0.1",
    webhook_timeout_s=2.0,
    webhook_retry_base_s=0.3,
    webhook_max_attempts=4,
    webhook_sweep_interval_s=0.2,
    webhook_dispatch_lease_s=3.0,
)
ALARMS = ["alarm.raised", "alarm.cleared"]


@pytest.fixture(scope="module", params=MODES)
def hstack(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Iterator:
    with make_stack(request.param, tmp_path_factory.mktemp(f"hooks-{request.param}")) as s:
        yield with_webhook_settings(s, WEBHOOK_SETTINGS)


@pytest.fixture(scope="module")
def workers(hstack: Stack) -> Iterator[dict[str, WorkerProcess]]:
    held = {"current": start_worker(hstack)}
    yield held
    held["current"].stop()


@pytest.fixture(scope="module")
def hclient(hstack: Stack, workers: dict) -> Iterator[TestClient]:
    with TestClient(create_app(hstack.settings)) as c:
        yield c


@pytest.fixture(scope="module")
def htokens(hstack: Stack) -> dict[str, str]:
    return {role: hstack.token(role) for role in ("mover", "operator", "admin")}


@pytest.fixture(scope="module")
def receiver(hstack: Stack) -> Iterator[Receiver]:
    with Receiver() as r:
        yield r


def _register(client: TestClient, admin: str, url: str, events: list[str]) -> tuple[int, str]:
    secret = generate_secret()
    r = client.post(
        "/api/v1/webhooks",
        headers=auth(admin),
        json={"url": url, "secret": secret, "events": events},
    )
    assert r.status_code == 201, r.text
    assert r.json()["secret"] == secret
    return r.json()["id"], secret


def _scan(client: TestClient, tokens: dict, seg: dict, content: bytes, worker: Any) -> dict:
    r = upload(client, tokens["mover"], seg["id"], content, kind="comparison")
    assert r.status_code == 201 and r.json()["comparison_queued"], r.text
    return wait_for_comparison(
        client, tokens["operator"], r.json()["comparison"]["id"], worker=worker
    )


def _reference_segment(client: TestClient, tokens: dict) -> dict:
    seg = make_segment(client, tokens["admin"], start=500.0, end=550.0)
    assert upload(client, tokens["mover"], seg["id"], REFERENCE).status_code == 201
    return seg


def _deliveries(client: TestClient, admin: str, endpoint_id: int) -> list[dict]:
    r = client.get(f"/api/v1/webhooks/{endpoint_id}/deliveries", headers=auth(admin))
    assert r.status_code == 200, r.text
    return r.json()["data"]


def _wait_delivery(
    client: TestClient, admin: str, endpoint_id: int, event: str, status: str, timeout_s: float = 45
) -> dict:
    deadline = time.monotonic() + timeout_s
    while True:
        found = [d for d in _deliveries(client, admin, endpoint_id) if d["event_type"] == event]
        if found and found[0]["status"] == status:
            return found[0]
        assert time.monotonic() < deadline, found
        time.sleep(0.1)


def _verified(hits: list[Hit], secret: str) -> list[dict]:
    """Every hit verifies under the endpoint's secret; their bodies, parsed."""
    for h in hits:
        verify(h.headers, h.body, secret)
    return [json.loads(h.body) for h in hits]


def _of_message(hits: list[Hit], msg_id: str) -> list[Hit]:
    return [h for h in hits if h.headers["webhook-id"] == msg_id]


def test_alarm_levels_follow_the_rule() -> None:
    def anomaly(dev: float, size: float, n: int = 100, envelope: bool = False) -> Anomaly:
        return Anomaly(
            max_deviation_m=dev, bbox_min=[0, 0, 0], bbox_max=[size, 0.01, 0.01], n_points=n,
            in_envelope=envelope, severity="critical" if envelope else "high",
        )  # fmt: skip

    rule = Thresholds()
    assert anomaly_level(anomaly(0.01, 0.05), rule) is None
    assert anomaly_level(anomaly(0.06, 0.05), rule) == "warning"
    assert anomaly_level(anomaly(0.01, 0.30), rule) == "warning"
    assert anomaly_level(anomaly(0.25, 0.05), rule) == "critical"
    assert anomaly_level(anomaly(0.01, 1.5), rule) == "critical"
    assert anomaly_level(anomaly(0.30, 0.30, n=5), rule) is None  # too few points: noise
    assert anomaly_level(anomaly(0.001, 0.01, n=1, envelope=True), rule) == "critical"


def test_registration_refuses_unsafe_urls_and_never_shows_the_secret(
    hclient: TestClient, htokens: dict, receiver: Receiver
) -> None:
    admin = auth(htokens["admin"])
    for url, why in [
        ("http://169.254.169.254/latest", "link-local"),
        ("http://10.1.2.3/hook", "private"),
        ("ftp://127.0.0.1/x", "only http and https"),
        ("http://user:pw@127.0.0.1/", "user name or password"),
    ]:
        r = hclient.post("/api/v1/webhooks", headers=admin, json={"url": url, "events": ALARMS})
        assert r.status_code == 422 and why in r.json()["detail"], (url, r.text)
    bad = hclient.post(
        "/api/v1/webhooks",
        headers=admin,
        json={"url": receiver.base_url + "/x", "secret": "whsec_short", "events": ALARMS},
    )
    assert bad.status_code == 422 and "secret" in bad.json()["detail"]
    unknown = {"url": receiver.base_url + "/x", "events": ["alarm.exploded"]}
    assert hclient.post("/api/v1/webhooks", headers=admin, json=unknown).status_code == 422
    operator = hclient.post(
        "/api/v1/webhooks", headers=auth(htokens["operator"]), json={**unknown, "events": ALARMS}
    )
    assert operator.status_code == 403
    made = hclient.post(
        "/api/v1/webhooks", headers=admin, json={"url": receiver.base_url + "/x", "events": ALARMS}
    )
    assert made.status_code == 201 and made.json()["secret"].startswith("whsec_")
    shown = hclient.get(f"/api/v1/webhooks/{made.json()['id']}", headers=admin).json()
    listed = hclient.get("/api/v1/webhooks", headers=admin).json()
    assert "secret" not in shown and all("secret" not in e for e in listed["data"])
    assert made.json()["secret"] not in json.dumps(listed)
    # Not needed by later tests (it would receive their alarms): removed.
    assert hclient.delete(f"/api/v1/webhooks/{shown['id']}", headers=admin).status_code == 204


def test_alarms_reach_receivers_through_errors_timeouts_429_and_410(
    hstack: Stack, hclient: TestClient, htokens: dict, receiver: Receiver, workers: dict
) -> None:
    admin = htokens["admin"]
    plans = {
        "ok": [200],
        "flaky": [500, 200],
        "slow": [("sleep", 3.0, 200), 200],  # the first attempt times out (2 s)
        "busy": [("retry-after", 429, 2), 200],
        "gone": [410],
    }
    endpoints = {
        name: _register(hclient, admin, receiver.plan(f"/{name}", *plan), ALARMS)
        for name, plan in plans.items()
    }
    seg = _reference_segment(hclient, htokens)
    job = _scan(hclient, htokens, seg, CHANGED, workers["current"])
    assert job["status"] == "done", job
    op = auth(htokens["operator"])
    (alarm,) = hclient.get(f"/api/v1/alarms?segment_id={seg['id']}", headers=op).json()["data"]
    assert alarm["status"] == "active" and alarm["level"] == "critical"
    assert alarm["raised_by_comparison_id"] == job["id"]
    assert alarm["chainage_m"] == pytest.approx(500.0 + 2.75, abs=0.2)

    for name in ("ok", "flaky", "slow", "busy"):
        endpoint_id, secret = endpoints[name]
        delivery = _wait_delivery(hclient, admin, endpoint_id, "alarm.raised", "delivered")
        hits = _of_message(receiver.hits_for(f"/{name}"), delivery["msg_id"])
        bodies = _verified(hits, secret)
        assert len(hits) == len(delivery["log"]) == delivery["attempts"]
        assert len({h.body for h in hits}) == 1  # every attempt sends the same bytes
        body = bodies[0]
        assert body["type"] == "alarm.raised" and body["data"]["level"] == "critical"
        assert body["data"]["segment"] == "S01" and body["data"]["alarm_id"] == alarm["id"]
        assert body["data"]["anomaly"]["kind"] == "appeared"
        assert body["data"]["dashboard_url"].endswith(f"#alarm-{alarm['id']}")
        assert [a["outcome"] for a in delivery["log"]][-1] == "delivered"
        assert delivery["log"][-1]["status_code"] == 200
    ok = _wait_delivery(hclient, admin, endpoints["ok"][0], "alarm.raised", "delivered")
    assert ok["attempts"] == 1
    flaky = _wait_delivery(hclient, admin, endpoints["flaky"][0], "alarm.raised", "delivered")
    assert [a["status_code"] for a in flaky["log"]] == [500, 200]
    slow = _wait_delivery(hclient, admin, endpoints["slow"][0], "alarm.raised", "delivered")
    assert slow["log"][0]["status_code"] is None and "timed out" in slow["log"][0]["error"]
    busy = _wait_delivery(hclient, admin, endpoints["busy"][0], "alarm.raised", "delivered")
    assert busy["log"][0]["status_code"] == 429 and busy["log"][0]["retry_after_s"] == 2.0
    busy_hits = receiver.hits_for("/busy")
    assert busy_hits[1].at - busy_hits[0].at >= 1.9  # Retry-After honoured, not the 0.3 s backoff

    gone_id, gone_secret = endpoints["gone"]
    gone = _wait_delivery(hclient, admin, gone_id, "alarm.raised", "failed")
    assert gone["last_status_code"] == 410 and gone["attempts"] == 1
    shown = hclient.get(f"/api/v1/webhooks/{gone_id}", headers=auth(admin)).json()
    assert shown["enabled"] is False and "410" in shown["disabled_reason"]
    _verified(receiver.hits_for("/gone"), gone_secret)

    # The next comparison without the obstacle clears the alarm; the 410 endpoint hears nothing.
    clean = _scan(hclient, htokens, seg, UNCHANGED, workers["current"])
    assert clean["status"] == "done", clean
    cleared = hclient.get(f"/api/v1/alarms/{alarm['id']}", headers=op).json()
    assert cleared["status"] == "cleared" and cleared["cleared_by_comparison_id"] == clean["id"]
    for name in ("ok", "flaky", "slow", "busy"):
        endpoint_id, secret = endpoints[name]
        delivery = _wait_delivery(hclient, admin, endpoint_id, "alarm.cleared", "delivered")
        (body,) = {h.body for h in _of_message(receiver.hits_for(f"/{name}"), delivery["msg_id"])}
        assert json.loads(body)["data"]["alarm_id"] == alarm["id"]
    time.sleep(1.0)
    assert len(receiver.hits_for("/gone")) == 1
    assert [d["event_type"] for d in _deliveries(hclient, admin, gone_id)] == ["alarm.raised"]
    assert hstack.count(WebhookMessage, WebhookMessage.alarm_id == alarm["id"]) == 2 * 4 + 1

    ack = hclient.post(
        f"/api/v1/alarms/{alarm['id']}/acknowledge", headers=op, json={"note": "crew sent"}
    )
    assert ack.status_code == 200, ack.text
    assert ack.json()["acknowledged_by"] == "test operator" and ack.json()["acknowledge_note"]
    assert (
        hclient.get(f"/api/v1/alarms?status=active&segment_id={seg['id']}", headers=op).json()[
            "count"
        ]
        == 0
    )

    # Replay: the same message again, same webhook-id and body.
    before = len(receiver.hits_for("/ok"))
    r = hclient.post(
        f"/api/v1/webhooks/{endpoints['ok'][0]}/deliveries/{ok['id']}/replay", headers=auth(admin)
    )
    assert r.status_code == 202, r.text
    hits = receiver.wait_for("/ok", before + 1, 30, "after the replay")
    assert hits[-1].headers["webhook-id"] == ok["msg_id"] and hits[-1].body == hits[0].body
    replayed = _wait_delivery(hclient, admin, endpoints["ok"][0], "alarm.raised", "delivered")
    assert len(replayed["log"]) == 2


def test_a_failed_comparison_sends_comparison_failed(
    hclient: TestClient, htokens: dict, receiver: Receiver, workers: dict
) -> None:
    endpoint_id, secret = _register(
        hclient, htokens["admin"], receiver.plan("/failures", 200), ["comparison.failed"]
    )
    seg = _reference_segment(hclient, htokens)
    few = tube_scan(seed=4, length_m=0.05).select(np.arange(5))
    job = _scan(hclient, htokens, seg, cloud_bytes(few), workers["current"])
    assert job["status"] == "failed"
    delivery = _wait_delivery(
        hclient, htokens["admin"], endpoint_id, "comparison.failed", "delivered"
    )
    (body,) = _verified(_of_message(receiver.hits_for("/failures"), delivery["msg_id"]), secret)
    assert body["type"] == "comparison.failed" and body["data"]["comparison_id"] == job["id"]
    assert "too few" in body["data"]["error"]
    # Alarm-only endpoints are not told about failures.
    assert all(
        json.loads(h.body)["type"] != "comparison.failed"
        for h in receiver.hits
        if h.path != "/failures"
    )


def test_a_worker_killed_during_delivery_delivers_after_restart(
    hstack: Stack, hclient: TestClient, htokens: dict, receiver: Receiver, workers: dict
) -> None:
    admin = htokens["admin"]
    endpoint_id, secret = _register(
        hclient, admin, receiver.plan("/hang", ("hang", 200), 200), ["alarm.raised"]
    )
    seg = _reference_segment(hclient, htokens)
    job = _scan(hclient, htokens, seg, CHANGED, workers["current"])
    assert job["status"] == "done"
    receiver.wait_for("/hang", 1, 60, "before the kill")
    workers["current"].kill()  # SIGKILL mid-attempt: no answer, nothing recorded
    (pending,) = _deliveries(hclient, admin, endpoint_id)
    assert pending["status"] == "pending" and pending["log"] == []
    workers["current"] = start_worker(hstack)
    hits = receiver.wait_for("/hang", 2, 60, "after the restart")
    assert hits[0].headers["webhook-id"] == hits[1].headers["webhook-id"] == pending["msg_id"]
    assert hits[0].body == hits[1].body
    _verified(hits, secret)
    done = _wait_delivery(hclient, admin, endpoint_id, "alarm.raised", "delivered")
    assert done["attempts"] == 2 and [a["number"] for a in done["log"]] == [2]
    assert len(_deliveries(hclient, admin, endpoint_id)) == 1  # one message, never a new id


def test_metrics_count_the_deliveries_the_worker_made(
    hstack: Stack, hclient: TestClient, htokens: dict, receiver: Receiver, workers: dict
) -> None:
    admin = htokens["admin"]
    plans = {"m-ok": [200], "m-flaky": [500, 200], "m-down": [500]}  # m-down: given up
    ids = {
        name: str(_register(hclient, admin, receiver.plan(f"/{name}", *plan), ["alarm.raised"])[0])
        for name, plan in plans.items()
    }
    seg = _reference_segment(hclient, htokens)
    before = _scrape(hclient)
    job = _scan(hclient, htokens, seg, CHANGED, workers["current"])
    assert job["status"] == "done", job
    _wait_delivery(hclient, admin, int(ids["m-down"]), "alarm.raised", "failed")
    deadline = time.monotonic() + 45  # every endpoint of this module's tests settles
    while hstack.count(WebhookMessage, WebhookMessage.status == "pending"):
        assert time.monotonic() < deadline
        time.sleep(0.1)
    after = _scrape(hclient)

    def grown(name: str, **labels: str) -> float:
        key = (name, tuple(sorted(labels.items())))
        return after.get(key, 0.0) - before.get(key, 0.0)

    messages, attempts = "tubewatch_webhook_messages", "tubewatch_webhook_attempts_total"
    assert grown(messages, endpoint=ids["m-ok"], status="delivered") == 1
    assert grown(messages, endpoint=ids["m-flaky"], status="delivered") == 1
    assert grown(messages, endpoint=ids["m-down"], status="failed") == 1
    assert grown(attempts, endpoint=ids["m-ok"], outcome="delivered") == 1
    assert grown(attempts, endpoint=ids["m-flaky"], outcome="retry") == 1
    assert grown(attempts, endpoint=ids["m-flaky"], outcome="delivered") == 1
    assert (
        grown(attempts, endpoint=ids["m-down"], outcome="retry")
        == WEBHOOK_SETTINGS["webhook_max_attempts"]
    )
    assert grown(attempts, endpoint=ids["m-down"], outcome="delivered") == 0
    # Latency, event to 2xx: one observation per delivered message of this alarm (the
    # module's other endpoints hear it too), each within the test's time.
    (alarm,) = hclient.get(
        f"/api/v1/alarms?segment_id={seg['id']}", headers=auth(htokens["operator"])
    ).json()["data"]
    delivered = hstack.count(
        WebhookMessage,
        WebhookMessage.alarm_id == alarm["id"],
        WebhookMessage.status == "delivered",
    )
    latency = "tubewatch_webhook_delivery_latency_seconds"
    assert delivered >= 2
    assert grown(latency + "_count", event_type="alarm.raised") == delivered
    assert grown(latency + "_bucket", event_type="alarm.raised", le="+Inf") == delivered
    assert 0 < grown(latency + "_sum", event_type="alarm.raised") < delivered * 120
    assert after[("tubewatch_webhook_oldest_pending_seconds", ())] == 0


def _scrape(client: TestClient) -> dict[tuple[str, tuple[tuple[str, str], ...]], float]:
    r = client.get("/metrics")
    assert r.status_code == 200, r.text
    return {
        (s.name, tuple(sorted(s.labels.items()))): s.value
        for family in text_string_to_metric_families(r.text)
        for s in family.samples
    }


def test_the_outbox_row_is_in_the_alarm_transaction(hstack: Stack, tmp_path: Path) -> None:
    """A rolled-back result leaves neither alarm nor outbox row (same transaction)."""
    from backend.alarms.models import Alarm, WebhookEndpoint
    from backend.alarms.rules import on_comparison_done
    from backend.core.context import ServiceContext
    from backend.models import Comparison

    ctx = ServiceContext.create(hstack.settings)
    try:
        with ctx.sessions() as session:
            active = sa.select(Alarm.segment_id).where(Alarm.status == "active")
            comparison = session.scalars(
                sa.select(Comparison).where(
                    Comparison.status == "done", Comparison.segment_id.not_in(active)
                )
            ).first()
            assert comparison is not None
            assert session.query(WebhookEndpoint).filter_by(enabled=True).count() > 0
            alarms_before = session.query(Alarm).count()
            messages_before = session.query(WebhookMessage).count()
            hit = Anomaly(
                comparison_id=comparison.id, segment_id=comparison.segment_id, index=999,
                kind="intrusion", centroid=[0, 0, 0], bbox_min=[0, 0, 0], bbox_max=[0.1, 0.1, 0.1],
                local_chainage_m=1.0, chainage_m=1.0, max_deviation_m=0.5, mean_deviation_m=0.3,
                n_points=100, severity="critical", in_envelope=True,
            )  # fmt: skip
            session.add(hit)
            ids = on_comparison_done(session, comparison.id, [hit], "http://dash")
            assert ids and session.query(WebhookMessage).count() == messages_before + len(ids)
            session.rollback()
            assert session.query(Alarm).count() == alarms_before
            assert session.query(WebhookMessage).count() == messages_before
    finally:
        ctx.close()
