"""The worker's side of observability, through real worker processes: its log lines name the
comparison job and the request that queued it; on Redis it sends Celery events and heartbeats
(Flower and Celery exporters see it), on the local SQLite broker it runs as before; with a
metrics port it serves its tasks' counts and durations, summed over its pool processes."""

from __future__ import annotations

import dataclasses
import json
import threading
import time
import uuid
from typing import Any

import httpx
import pytest
from fastapi.testclient import TestClient
from prometheus_client.parser import text_string_to_metric_families

from backend.alarms.rules import DELIVER_TASK
from backend.core.broker import COMPARE_TASK, make_celery, send_comparison
from backend.core.logs import log_context
from tests.backend.stack import (
    Stack,
    WorkerProcess,
    auth,
    free_port,
    make_segment,
    start_worker,
    upload,
)
from tests.worker.test_comparisons import CHANGED, REFERENCE

NO_SUCH_JOB = 987_654_321
"""A comparison id no row has: the task claims nothing and logs that it skipped it (fast)."""
NO_SUCH_MESSAGE = 987_654_321
"""A webhook message id no row has: the delivery task finds nothing due (fast)."""


def _wait_for_line(worker: WorkerProcess, needle: str, timeout_s: float = 60.0) -> str:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        text = worker.log_path.read_text(errors="replace") if worker.log_path.exists() else ""
        for line in text.splitlines():
            if needle in line:
                return line
        time.sleep(0.2)
    raise AssertionError(f"no line with {needle!r} in the worker log:\n{worker.log_tail()}")


def test_a_jobs_lines_name_it_and_the_request_that_queued_it(
    client: TestClient, tokens: dict[str, str], worker: WorkerProcess
) -> None:
    seg = make_segment(client, tokens["admin"], start=900.0, end=950.0)
    assert upload(client, tokens["mover"], seg["id"], REFERENCE).status_code == 201
    rid = f"upload-{uuid.uuid4().hex[:8]}"
    r = client.post(
        f"/api/v1/segments/{seg['id']}/scans",
        headers={**auth(tokens["mover"]), "X-Request-ID": rid},
        files={"file": ("c.pcd", CHANGED, "application/octet-stream")},
        data={"kind": "comparison"},
    )
    assert r.status_code == 201 and r.headers["x-request-id"] == rid, r.text
    job = r.json()["comparison"]["id"]
    # The worker of these tests writes text lines: "... [req=<id> job=<id>] message".
    line = _wait_for_line(worker, f"comparison {job} done", timeout_s=120)
    assert f"[req={rid} job={job}]" in line, line


def test_on_redis_the_worker_sends_events_and_json_lines(stack: Stack) -> None:
    if stack.mode != "postgres":
        pytest.skip("Celery events and heartbeats need Redis (the SQLite broker has no fanout)")
    # A queue of its own, so the session's worker does not take the message.
    settings = stack.settings.model_copy(update={"queue_name": f"{stack.settings.queue_name}-ev"})
    env = {"TUBEWATCH_LOG_FORMAT": "json", "TUBEWATCH_QUEUE_NAME": settings.queue_name}
    json_stack = dataclasses.replace(stack, env={**stack.env, **env})
    app = make_celery(settings)
    seen: list[dict[str, Any]] = []
    with app.connection() as conn:
        receiver = app.events.Receiver(conn, handlers={"*": seen.append})
        listening = threading.Thread(
            target=lambda: receiver.capture(limit=None, timeout=None, wakeup=False), daemon=True
        )
        listening.start()
        time.sleep(0.5)  # the receiver's queue is bound before anything is sent
        worker = start_worker(json_stack)
        try:
            with log_context(request="evt-req-1"):
                send_comparison(app, settings, NO_SUCH_JOB)
            line = json.loads(_wait_for_line(worker, f"comparison {NO_SUCH_JOB} skipped", 20))
            deadline = time.monotonic() + 20
            while time.monotonic() < deadline and not _has_all(seen, worker.hostname):
                time.sleep(0.2)
        finally:
            receiver.should_stop = True
            worker.stop()
    assert line["job_id"] == NO_SUCH_JOB and line["request_id"] == "evt-req-1", line
    assert line["level"] == "INFO" and line["logger"] == "worker.comparison"
    kinds = {(e["type"], e.get("hostname")) for e in seen}
    assert ("worker-online", worker.hostname) in kinds
    assert ("worker-heartbeat", worker.hostname) in kinds  # not run --without-heartbeat
    sent = [e for e in seen if e["type"] == "task-sent"]  # task_send_sent_event, producer side
    started = [e for e in seen if e["type"] == "task-started"]  # worker_send_task_events
    assert sent and sent[0]["name"] == "tubewatch.compare_scans", seen
    assert started and started[0]["uuid"] == sent[0]["uuid"]


def _has_all(seen: list[dict[str, Any]], hostname: str) -> bool:
    kinds = {e["type"] for e in seen if e.get("hostname") == hostname} | {
        e["type"] for e in seen if e["type"] == "task-sent"
    }
    return {"worker-online", "worker-heartbeat", "task-sent", "task-started"} <= kinds


def test_on_the_sqlite_broker_events_stay_off(stack: Stack) -> None:
    conf = make_celery(stack.settings).conf
    on_redis = stack.mode == "postgres"
    assert conf.worker_send_task_events is on_redis and conf.task_send_sent_event is on_redis


def test_with_a_metrics_port_the_worker_serves_its_tasks_counts_and_durations(
    stack: Stack,
) -> None:
    # A queue of its own, so the session's worker takes none of these messages.
    settings = stack.settings.model_copy(update={"queue_name": f"{stack.settings.queue_name}-m"})
    port = free_port()
    env = {"TUBEWATCH_QUEUE_NAME": settings.queue_name, "TUBEWATCH_WORKER_METRICS_PORT": str(port)}
    worker = start_worker(dataclasses.replace(stack, env={**stack.env, **env}))
    app = make_celery(settings)
    try:
        send_comparison(app, settings, NO_SUCH_JOB)
        for _ in range(2):
            app.send_task(DELIVER_TASK, args=[NO_SUCH_MESSAGE], queue=settings.queue_name)
        _wait_for_line(worker, f"comparison {NO_SUCH_JOB} skipped", 30)
        deadline = time.monotonic() + 30
        while True:  # the pool process writes its values as each task ends
            samples = _samples(httpx.get(f"http://127.0.0.1:{port}/metrics", timeout=5).text)
            if samples.get(("tubewatch_worker_tasks_total", DELIVER_TASK, "success")) == 2:
                break
            assert time.monotonic() < deadline, samples
            time.sleep(0.2)
    finally:
        worker.stop()
    # The tasks ran in the pool process; the main process's server summed its values.
    assert samples[("tubewatch_worker_tasks_total", COMPARE_TASK, "success")] == 1
    assert samples[("tubewatch_worker_tasks_received_total", COMPARE_TASK, "")] == 1
    assert samples[("tubewatch_worker_tasks_received_total", DELIVER_TASK, "")] == 2
    count = ("tubewatch_worker_task_duration_seconds_count", DELIVER_TASK, "success")
    assert samples[count] == 2
    assert 0 < samples[("tubewatch_worker_task_duration_seconds_sum", *count[1:])] < 30
    assert not [k for k in samples if k[0] == "tubewatch_worker_tasks_total" and k[2] != "success"]


def _samples(text: str) -> dict[tuple[str, str, str], float]:
    """(sample name, task, outcome) -> value, from the Prometheus text of a scrape."""
    out: dict[tuple[str, str, str], float] = {}
    for family in text_string_to_metric_families(text):
        for sample in family.samples:
            if "task" in sample.labels and "le" not in sample.labels:
                key = (sample.name, sample.labels["task"], sample.labels.get("outcome", ""))
                out[key] = sample.value
    return out
