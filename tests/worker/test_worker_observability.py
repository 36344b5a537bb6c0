"""The worker's side of observability, through real worker processes: its log lines name the
comparison job and the request that queued it."""

from __future__ import annotations

import time
import uuid

from fastapi.testclient import TestClient

from tests.backend.stack import WorkerProcess, auth, make_segment, upload
from tests.worker.test_comparisons import CHANGED, REFERENCE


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
