"""The seventeen defects of issue 12, each with the test that failed before its fix.

Every refused request must be a 4xx that names the problem as ``application/problem+json``,
change nothing stored, and never be a 500.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import socket
import threading
import time
import uuid
from collections.abc import Iterator
from typing import Any

import pytest
import uvicorn
from fastapi.testclient import TestClient

from backend.api.app import create_app
from backend.core.context import ServiceContext
from backend.models import Artefact, Comparison, Scan, Segment, Tube
from backend.schemas import MAX_ID, MAX_SKIP
from tests.backend.scenes import tube_scan
from tests.backend.stack import Stack, auth, cloud_bytes, free_port, make_segment, upload
from tubewatch.scan.protocol import (
    ErrorCode,
    ErrorFrame,
    RunHeader,
    decode_frame,
    encode_run_header,
)

BIG = MAX_SKIP + 1  # 2^63: beyond any id and any skip
SMALL = cloud_bytes(tube_scan(seed=31, length_m=0.6))
OTHER = cloud_bytes(tube_scan(seed=32, length_m=0.6))
PROBLEM = "application/problem+json"


def problem(r: Any, status: int, type_: str | None = None) -> dict[str, Any]:
    """The answer is the problem ``status`` (of ``type_``), as RFC 9457 JSON."""
    assert r.status_code == status, (r.status_code, r.text[:500])
    assert r.headers["content-type"].startswith(PROBLEM), r.headers["content-type"]
    body: dict[str, Any] = r.json()
    assert {"type", "title", "status", "detail", "instance"} <= set(body), body
    assert body["status"] == status and body["type"].startswith("urn:tubewatch:problem:")
    if type_ is not None:
        assert body["type"] == f"urn:tubewatch:problem:{type_}", body
    return body


@pytest.fixture(scope="module")
def world(client: TestClient, tokens: dict[str, str]) -> dict[str, int]:
    """A segment with a reference and a comparison scan."""
    seg = make_segment(client, tokens["admin"], start=9000.0, end=9100.0)
    ref = upload(client, tokens["mover"], seg["id"], SMALL, kind="reference")
    cmp_ = upload(client, tokens["mover"], seg["id"], OTHER, kind="comparison")
    assert ref.status_code == 201 and cmp_.status_code == 201, (ref.text, cmp_.text)
    return {
        "tube": seg["tube_id"],
        "segment": seg["id"],
        "reference": ref.json()["id"],
        "scan": cmp_.json()["id"],
    }


def _stored(stack: Stack) -> tuple[list[str], list[str], list[str]]:
    storage = stack.storage()
    tmp = sorted(p.name for p in storage.tmp_dir.iterdir())
    return storage.files("scans"), storage.files("bags"), tmp


# 1 ---------------------------------------------------------------------------------------


def test_1_ids_and_skips_beyond_64_bits_are_422_not_500(
    client: TestClient, tokens: dict[str, str], world: dict[str, int]
) -> None:
    admin = auth(tokens["admin"])
    schema = client.get("/openapi.json").json()
    tried = 0
    for path, operations in schema["paths"].items():
        if "{" not in path:
            continue
        concrete = path
        for name in ("tube_id", "segment_id", "scan_id", "comparison_id", "anomaly_id", "mover_id",
                     "token_id", "alarm_id", "endpoint_id", "delivery_id", "track_id"):  # fmt: skip
            concrete = concrete.replace("{" + name + "}", str(BIG))
        concrete = concrete.replace("{fmt}", "las")
        if concrete == path:
            continue  # a run id or an artefact's name: no integer
        for method in operations:
            r = client.request(method, concrete, headers=admin, json={})
            assert r.status_code != 500, (method, concrete, r.text)
            problem(r, 422, "validation")
            tried += 1
    assert tried > 30
    r = client.get(f"/api/v1/tubes?skip={BIG}", headers=admin)
    assert "skip" in problem(r, 422)["detail"]
    r = client.put(
        f"/api/v1/segments/{world['segment']}/reference", headers=admin, json={"scan_id": BIG}
    )
    problem(r, 422)
    r = client.post(f"/api/v1/alarms/{BIG}/acknowledge", headers=admin, json={})
    problem(r, 422)
    r = client.put(
        f"/api/v1/tubes/{world['tube']}/alarm-rule", headers=admin, json={"min_points": BIG}
    )
    problem(r, 422)
    r = client.get(f"/api/v1/alarms?segment_id={BIG}", headers=admin)
    problem(r, 422)
    # The keys are 32-bit INTEGERs in PostgreSQL: the bound is theirs, not 64 bits.
    problem(client.get(f"/api/v1/segments/{MAX_ID + 1}", headers=admin), 422, "validation")
    problem(client.get(f"/api/v1/segments/{MAX_ID}", headers=admin), 404)
    problem(client.delete(f"/api/v1/tokens/{MAX_ID + 1}", headers=admin), 422, "validation")


# 2 ---------------------------------------------------------------------------------------


def test_2_nan_and_infinity_in_json_are_422_that_can_be_encoded(
    client: TestClient, tokens: dict[str, str], world: dict[str, int]
) -> None:
    admin = {**auth(tokens["admin"]), "Content-Type": "application/json"}
    seg_url = f"/api/v1/tubes/{world['tube']}/segments"
    cmp_url = f"/api/v1/segments/{world['segment']}/comparisons"
    rule_url = f"/api/v1/tubes/{world['tube']}/alarm-rule"
    sid = world["scan"]
    cases = [
        (seg_url, b'{"name":"r","chainage_start_m":NaN,"chainage_end_m":5}'),
        (seg_url, b'{"name":"r","chainage_start_m":-Infinity,"chainage_end_m":5}'),
        (seg_url, b'{"name":"r","chainage_start_m":0,"chainage_end_m":1e999}'),
        (cmp_url, b'{"scan_id":%d,"threshold_m":NaN}' % sid),
        (cmp_url, b'{"scan_id":1e400}'),
        (cmp_url, b'{"scan_id":%d,"params":{"threshold_m":NaN}}' % sid),
        (rule_url, b'{"warning_deviation_m":NaN}'),
        (rule_url, b'{"critical_deviation_m":Infinity}'),
    ]
    before = client.get(seg_url, headers=admin).json()["count"]
    for url, body in cases:
        method = "PUT" if url == rule_url else "POST"
        r = client.request(method, url, headers=admin, content=body)
        found = problem(r, 422, "invalid-json")
        assert "NaN" in found["detail"] or "too large" in found["detail"], found
        json.loads(r.content)  # strictly valid JSON: no NaN came back
    assert client.get(seg_url, headers=admin).json()["count"] == before


# 3 ---------------------------------------------------------------------------------------


def test_3_clients_set_a_small_bounded_subset_of_the_comparison_parameters(
    client: TestClient, tokens: dict[str, str], world: dict[str, int]
) -> None:
    op = auth(tokens["operator"])
    url = f"/api/v1/segments/{world['segment']}/comparisons"
    sid = world["scan"]
    refused = [
        {"registration": {"max_iterations": 1_000_000_000}},
        {"registration": {"voxel_size_m": -1}},
        {"threshold_m": 0},
        {"threshold_m": 0.6},
        {"tube": {"envelope": {"radius_m": 1e6}}},
        {"tube": {"step_m": 0.0001}},
    ]
    before = client.get(f"/api/v1/segments/{world['segment']}/comparisons", headers=op).json()
    for params in refused:
        r = client.post(url, headers=op, json={"scan_id": sid, "params": params})
        assert "params" in problem(r, 422, "validation")["detail"], params
    problem(client.post(url, headers=op, json={"scan_id": sid, "threshold_m": 0}), 422)
    after = client.get(f"/api/v1/segments/{world['segment']}/comparisons", headers=op).json()
    assert after["count"] == before["count"]
    envelope = {"centre_yz_m": [0.0, 1.2], "radius_m": 0.9}
    ok = client.post(
        url,
        headers=op,
        json={"scan_id": sid, "params": {"threshold_m": 0.03, "tube": {"envelope": envelope}}},
    )
    assert ok.status_code == 202, ok.text
    stored = ok.json()
    assert stored["threshold_m"] == 0.03 and stored["params"]["threshold_m"] == 0.03
    assert stored["params"]["tube"]["envelope"] == envelope
    # Everything else is the server's: the core's defaults, stored for reproduction.
    from tubewatch.compare.pipeline import PipelineParams

    defaults = PipelineParams().with_threshold(0.03).model_dump(mode="json")
    assert stored["params"]["registration"] == defaults["registration"]


# 4 ---------------------------------------------------------------------------------------


def _multipart(filename: bytes, content: bytes, fields: dict[str, str]) -> tuple[bytes, str]:
    boundary = "tw-" + uuid.uuid4().hex
    parts = [
        f'--{boundary}\r\nContent-Disposition: form-data; name="{k}"\r\n\r\n{v}\r\n'.encode()
        for k, v in fields.items()
    ]
    parts.append(
        f'--{boundary}\r\nContent-Disposition: form-data; name="file"; filename="'.encode()
        + filename
        + b'"\r\nContent-Type: application/octet-stream\r\n\r\n'
        + content
        + b"\r\n"
    )
    return b"".join(parts) + f"--{boundary}--\r\n".encode(), boundary


@pytest.mark.parametrize(
    "filename",
    [b"scan." + b"x" * 300, b"scan.pc\x00d", b"scan.\xff\xfe", b"a" * 400 + b".pcd", b"s\nx.pcd"],
    ids=["long-extension", "nul", "bad-utf8", "long-name", "newline"],
)
def test_4_upload_file_names_are_checked_not_500(
    client: TestClient, stack: Stack, tokens: dict[str, str], world: dict[str, int], filename: bytes
) -> None:
    before = _stored(stack)
    for url, fields in (
        (f"/api/v1/segments/{world['segment']}/scans", {"kind": "comparison"}),
        (f"/api/v1/tubes/{world['tube']}/runs", {}),
    ):
        body, boundary = _multipart(filename, SMALL, fields)
        headers = {
            **auth(tokens["mover"]),
            "Content-Type": f"multipart/form-data; boundary={boundary}",
        }
        r = client.post(url, headers=headers, content=body)
        assert r.status_code == 422, (url, filename[:40], r.status_code, r.text[:300])
        problem(r, 422)
        assert len(r.content) < 2000
    assert _stored(stack) == before


# 5 ---------------------------------------------------------------------------------------


def test_5_a_refused_bag_leaves_nothing_on_disk_and_no_server_path(
    client: TestClient, stack: Stack, tokens: dict[str, str], world: dict[str, int]
) -> None:
    before = _stored(stack)
    for name, content in (
        ("run.bag", b"#ROSBAG V2.0\n" + b"\0" * 5000),
        ("run.mcap", b"junk" * 999),
    ):
        r = client.post(
            f"/api/v1/tubes/{world['tube']}/runs",
            headers=auth(tokens["mover"]),
            files={"file": (name, content, "application/octet-stream")},
        )
        found = problem(r, 422, "bad-bag")
        assert "not a usable ROS bag" in found["detail"]
        assert str(stack.data_dir) not in r.text and "/tmp" not in r.text, r.text
    assert _stored(stack) == before


# 6 ---------------------------------------------------------------------------------------


def test_6_a_mover_cannot_replace_a_segments_reference(
    client: TestClient, stack: Stack, tokens: dict[str, str], world: dict[str, int]
) -> None:
    changed = cloud_bytes(tube_scan(seed=33, length_m=0.6, changed=True))
    r = upload(client, tokens["mover"], world["segment"], changed, kind="reference")
    assert "PUT /api/v1/segments" in problem(r, 409, "reference-exists")["detail"]
    seg = client.get(f"/api/v1/segments/{world['segment']}", headers=auth(tokens["admin"])).json()
    assert seg["reference_scan_id"] == world["reference"]
    assert stack.count(Scan, Scan.segment_id == world["segment"], Scan.kind == "reference") == 1
    # An admin's explicit reference upload is the admin's decision, as the PUT is.
    other = make_segment(client, tokens["admin"])
    assert upload(client, tokens["mover"], other["id"], SMALL).status_code == 201
    r = upload(client, tokens["admin"], other["id"], changed, kind="reference")
    assert r.status_code == 201 and r.json()["became_reference"], r.text


# 7 ---------------------------------------------------------------------------------------


def _ws_error(client: TestClient, token: str, messages: list[bytes | str]) -> ErrorFrame:
    with client.websocket_connect("/api/v1/stream/mover", headers=auth(token)) as ws:
        for m in messages:
            if isinstance(m, str):
                ws.send_text(m)
            else:
                ws.send_bytes(m)
        while True:
            frame = decode_frame(ws.receive_bytes())
            if isinstance(frame, ErrorFrame):
                return frame


def test_7_a_text_message_first_is_bad_magic_not_a_server_error(
    client: TestClient, tokens: dict[str, str], caplog: pytest.LogCaptureFixture
) -> None:
    err = _ws_error(client, tokens["mover"], ["hello"])
    assert err.code == ErrorCode.BAD_MAGIC and not err.retryable, err
    assert "KeyError" not in caplog.text


# 8 ---------------------------------------------------------------------------------------


def _done_comparison(stack: Stack, world: dict[str, int]) -> int:
    """A comparison row marked done with a viewer artefact (the link needs no points)."""
    ctx = ServiceContext.create(stack.settings)
    try:
        with ctx.sessions.begin() as s:
            job = Comparison(
                segment_id=world["segment"], reference_scan_id=world["reference"],
                scan_id=world["scan"], status="done", progress=1.0, stage="done",
                threshold_m=0.02, params={}, trigger="api", attempts=1,
            )  # fmt: skip
            s.add(job)
            s.flush()
            s.add(
                Artefact(
                    comparison_id=job.id,
                    name="viewer",
                    path="artefacts/none.npz",
                    sha256="0" * 64,
                    size_bytes=0,
                    media_type="application/octet-stream",
                )
            )
            return int(job.id)
    finally:
        ctx.close()


def test_8_the_viewer_link_comes_from_the_settings_never_the_host_header(
    client: TestClient, stack: Stack, tokens: dict[str, str], world: dict[str, int]
) -> None:
    cid = _done_comparison(stack, world)
    r = client.post(
        f"/api/v1/comparisons/{cid}/viewer-link",
        headers={**auth(tokens["operator"]), "Host": "evil.example:1"},
    )
    assert r.status_code == 201, r.text
    assert "evil" not in r.json()["url"]
    assert r.json()["url"].startswith(stack.settings.viewer_base_url + "/view/")
    configured = stack.settings.model_copy(update={"viewer_url": "https://viewer.tube.test/"})
    with TestClient(create_app(configured)) as other:
        r = other.post(
            f"/api/v1/comparisons/{cid}/viewer-link",
            headers={**auth(tokens["operator"]), "Host": "evil.example:1"},
        )
        assert r.json()["url"].startswith("https://viewer.tube.test/view/"), r.text


# 9 ---------------------------------------------------------------------------------------


def test_9_names_are_trimmed_before_they_are_checked_and_nul_is_refused(
    client: TestClient, stack: Stack, tokens: dict[str, str], world: dict[str, int]
) -> None:
    admin = auth(tokens["admin"])
    tubes_before = stack.count(Tube)
    for name in ("   ", "\t", "a\x00b", "two\nlines"):
        problem(client.post("/api/v1/tubes", headers=admin, json={"name": name}), 422)
        r = client.post(
            f"/api/v1/tubes/{world['tube']}/segments",
            headers=admin,
            json={"name": name, "chainage_start_m": 0, "chainage_end_m": 1},
        )
        problem(r, 422)
        r = client.post(
            "/api/v1/movers", headers=admin, json={"name": name, "sensor": {"axis_yz_m": [0, 1]}}
        )
        problem(r, 422)
        problem(
            client.post(
                "/api/v1/tokens", headers=admin, json={"role": "mover", "name": name + "x\x00"}
            ),
            422,
        )
    problem(
        client.post("/api/v1/tubes", headers=admin, json={"name": "t", "description": "a\x00"}), 422
    )
    assert stack.count(Tube) == tubes_before
    name = f"  trimmed-{uuid.uuid4().hex[:6]}  "
    r = client.post("/api/v1/tubes", headers=admin, json={"name": name})
    assert r.status_code == 201 and r.json()["name"] == name.strip(), r.text
    dup = client.post("/api/v1/tubes", headers=admin, json={"name": name.strip() + " "})
    problem(dup, 409)


# 10 --------------------------------------------------------------------------------------


def test_10_segment_chainage_is_bounded_and_lengths_stay_finite(
    client: TestClient, stack: Stack, tokens: dict[str, str]
) -> None:
    admin = auth(tokens["admin"])
    tube = client.post("/api/v1/tubes", headers=admin, json={"name": f"far-{uuid.uuid4().hex[:6]}"})
    url = f"/api/v1/tubes/{tube.json()['id']}/segments"
    for start, end in ((-1.7e308, 1.7e308), (0.0, 1.0e8), (-2.0e7, 0.0)):
        r = client.post(
            url, headers=admin, json={"name": "s", "chainage_start_m": start, "chainage_end_m": end}
        )
        problem(r, 422)
    assert stack.count(Segment, Segment.tube_id == tube.json()["id"]) == 0
    r = client.post(
        url, headers=admin, json={"name": "s", "chainage_start_m": -1e7, "chainage_end_m": 1e7}
    )
    assert r.status_code == 201 and r.json()["length_m"] == 2e7, r.text


# 11 --------------------------------------------------------------------------------------


def test_11_json_bodies_are_limited_and_refusals_do_not_repeat_the_input(
    client: TestClient, stack: Stack, tokens: dict[str, str]
) -> None:
    admin = auth(tokens["admin"])
    huge = "x" * (stack.settings.max_json_bytes + 10)
    r = client.post("/api/v1/tubes", headers=admin, json={"name": huge})
    problem(r, 413, "too-large")
    assert len(r.content) < 1000
    long = "y" * 200_000
    r = client.post("/api/v1/tubes", headers=admin, json={"name": long, "description": long})
    found = problem(r, 422, "validation")
    assert len(r.content) < 4000 and long[:300] not in r.text
    assert [e["loc"] for e in found["errors"]] == [["body", "name"], ["body", "description"]]

    # Chunked, without a length: counted as it comes.
    def chunks() -> Iterator[bytes]:
        yield b'{"name": "'
        for _ in range(40):
            yield b"z" * 65536
        yield b'"}'

    r = client.post(
        "/api/v1/tubes", headers={**admin, "Content-Type": "application/json"}, content=chunks()
    )
    problem(r, 413)
    r = client.post(
        "/api/v1/tubes", headers={**admin, "Content-Type": "text/plain"}, content=b'{"name": "t"}'
    )
    problem(r, 415, "unsupported-media-type")


# 12 --------------------------------------------------------------------------------------


class _Server:
    """The app in a real uvicorn server on a loopback port (a thread of this process)."""

    def __init__(self, app: Any) -> None:
        self.port = free_port()
        self.server = uvicorn.Server(
            uvicorn.Config(app, host="127.0.0.1", port=self.port, log_level="warning")
        )
        self.thread = threading.Thread(target=self.server.run, daemon=True)

    def __enter__(self) -> _Server:
        self.thread.start()
        deadline = time.monotonic() + 30
        while not self.server.started:
            assert time.monotonic() < deadline
            time.sleep(0.05)
        return self

    def __exit__(self, *_: object) -> None:
        self.server.should_exit = True
        self.thread.join(10)


def _trickle(
    port: int, head: bytes, body: bytes, every_s: float, limit_s: float
) -> tuple[bytes, float]:
    """Send ``head`` then ``body`` 4 bytes at a time; the answer and when it came."""
    started = time.monotonic()
    with socket.create_connection(("127.0.0.1", port), timeout=limit_s) as s:
        s.sendall(head)
        s.setblocking(False)
        answer = b""
        for i in range(0, len(body), 4):
            with contextlib.suppress(BlockingIOError, OSError):
                s.sendall(body[i : i + 4])
            with contextlib.suppress(BlockingIOError):
                answer += s.recv(65536)
            if answer or time.monotonic() - started > limit_s:
                break
            time.sleep(every_s)
        s.setblocking(True)
        s.settimeout(5)
        try:
            while b"\r\n\r\n" not in answer:
                more = s.recv(65536)
                if not more:
                    break
                answer += more
        except OSError:
            pass
    return answer, time.monotonic() - started


def test_12_a_body_trickling_in_is_cut_off_with_408(
    stack: Stack, tokens: dict[str, str], world: dict[str, int]
) -> None:
    settings = stack.settings.model_copy(
        update={"body_grace_s": 1.0, "body_min_bytes_per_s": 2000.0, "body_idle_timeout_s": 5.0}
    )
    body, boundary = _multipart(b"slow.pcd", SMALL, {"kind": "comparison"})
    head = (
        f"POST /api/v1/segments/{world['segment']}/scans HTTP/1.1\r\nHost: 127.0.0.1\r\n"
        f"Authorization: Bearer {tokens['mover']}\r\nContent-Length: {len(body)}\r\n"
        f"Content-Type: multipart/form-data; boundary={boundary}\r\n\r\n"
    ).encode()
    before = _stored(stack)
    with _Server(create_app(settings)) as server:
        answer, took = _trickle(server.port, head, body, 0.1, 30.0)
        assert answer.startswith(b"HTTP/1.1 408"), answer[:300]
        assert b"body-too-slow" in answer and took < 10, took
        json_body = json.dumps({"name": "slow"}).encode() * 50
        head = (
            f"POST /api/v1/tubes HTTP/1.1\r\nHost: 127.0.0.1\r\nAuthorization: Bearer "
            f"{tokens['admin']}\r\nContent-Length: {len(json_body)}\r\n"
            "Content-Type: application/json\r\n\r\n"
        ).encode()
        answer, took = _trickle(server.port, head, json_body, 0.1, 30.0)
        assert answer.startswith(b"HTTP/1.1 408"), answer[:300]
    assert _stored(stack) == before  # the temp file went with the refusal


# 13 --------------------------------------------------------------------------------------


def test_13_failed_authentication_is_throttled_and_tokens_have_quotas(
    stack: Stack, tokens: dict[str, str], world: dict[str, int]
) -> None:
    settings = stack.settings.model_copy(
        update={
            "auth_failures_per_minute": 5,
            "token_requests_per_minute": 1_000_000,
            "uploads_per_token_per_hour": 1,
            "comparisons_per_token_per_hour": 1,
        }
    )
    # Each throttle counts per key: a fresh key prefix keeps Redis counters of other tests out.
    settings = settings.model_copy(update={"redis_key_prefix": f"tw-test-{uuid.uuid4().hex[:8]}:"})
    with TestClient(create_app(settings)) as c:
        codes = [c.get("/api/v1/auth/me", headers=auth(f"tw_bad{i}")).status_code for i in range(8)]
        assert codes[:5] == [401] * 5 and codes[5:] == [429] * 3, codes
        r = c.get("/api/v1/auth/me", headers=auth(tokens["operator"]))
        found = problem(r, 429, "auth-throttled")  # even a good token, from that address
        assert int(r.headers["retry-after"]) >= 1 and "bad tokens" in found["detail"]
    with TestClient(
        create_app(
            settings.model_copy(update={"redis_key_prefix": "q" + settings.redis_key_prefix})
        )
    ) as c:
        mover = stack.token("mover", "quota mover")
        seg = make_segment(c, tokens["admin"])
        assert upload(c, mover, seg["id"], SMALL).status_code == 201
        r = upload(c, mover, seg["id"], OTHER, kind="comparison")
        assert "quota" in problem(r, 429, "quota-exceeded")["detail"]
        operator = stack.token("operator", "quota operator")
        url = f"/api/v1/segments/{world['segment']}/comparisons"
        assert (
            c.post(url, headers=auth(operator), json={"scan_id": world["scan"]}).status_code == 202
        )
        r = c.post(url, headers=auth(operator), json={"scan_id": world["scan"]})
        problem(r, 429, "quota-exceeded")
    rate = settings.model_copy(
        update={"token_requests_per_minute": 3, "redis_key_prefix": "r" + settings.redis_key_prefix}
    )
    with TestClient(create_app(rate)) as c:
        operator = stack.token("operator", "rate operator")
        codes = [c.get("/api/v1/tubes", headers=auth(operator)).status_code for _ in range(5)]
        assert codes == [200, 200, 200, 429, 429], codes


# 14 --------------------------------------------------------------------------------------


def test_14_a_run_goes_on_only_with_the_token_that_started_it(
    client: TestClient, stack: Stack, tokens: dict[str, str], world: dict[str, int]
) -> None:
    run_id = "own-" + uuid.uuid4().hex[:8]
    header = encode_run_header(
        RunHeader(run_id=run_id, tube_id=str(world["tube"]), direction=1, start_chainage_m=9000.0)
    )
    with client.websocket_connect("/api/v1/stream/mover", headers=auth(tokens["mover"])) as ws:
        ws.send_bytes(header)
        assert decode_frame(ws.receive_bytes()).__class__.__name__ == "ResumeFrame"
    other = stack.token("mover", "another mover")
    err = _ws_error(client, other, [header])
    assert err.code == ErrorCode.RUN_MISMATCH and "another token" in err.message, err
    with client.websocket_connect("/api/v1/stream/mover", headers=auth(tokens["mover"])) as ws:
        ws.send_bytes(header)  # its own token resumes it
        assert decode_frame(ws.receive_bytes()).__class__.__name__ == "ResumeFrame"


# 15 --------------------------------------------------------------------------------------


def test_15_every_answer_carries_security_headers(
    client: TestClient, tokens: dict[str, str]
) -> None:
    for path, headers in (
        ("/api/v1/health", {}),
        ("/api/v1/tubes", auth(tokens["operator"])),
        ("/api/v1/tubes", {}),
        ("/api/v1/nowhere", {}),
        ("/dashboard/", {}),
        ("/docs", {}),
        ("/openapi.json", {}),
    ):
        r = client.get(path, headers=headers)
        assert "frame-ancestors 'none'" in r.headers["content-security-policy"], path
        assert r.headers["x-frame-options"] == "DENY", path
        assert r.headers["x-content-type-options"] == "nosniff", path
        assert r.headers["referrer-policy"] == "no-referrer", path
    page = client.get("/dashboard/").headers["content-security-policy"]
    assert "default-src 'self'" in page and "frame-src" in page  # the viewer's iframe


def test_15_the_viewer_page_may_be_framed_by_the_dashboard_only() -> None:
    from websockets.datastructures import Headers
    from websockets.http11 import Request

    from frontend.gate import Gate

    async def never(_: str) -> bool:
        return False

    gate = Gate(never, 1, "127.0.0.1", 0, "https://tubewatch.tube.test")
    for path in ("/view/abc", "/elsewhere"):
        answer = asyncio.run(gate._process_request(None, Request(path, Headers())))  # type: ignore[arg-type]
        assert answer is not None
        csp = answer.headers["Content-Security-Policy"]
        assert "frame-ancestors 'self' https://tubewatch.tube.test" in csp, csp
        assert answer.headers["X-Frame-Options"] == "SAMEORIGIN"
        assert answer.headers["X-Content-Type-Options"] == "nosniff"


# 16 --------------------------------------------------------------------------------------


def test_16_patching_a_webhook_url_is_checked_and_kept_and_port_0_is_refused(
    client: TestClient, tokens: dict[str, str]
) -> None:
    admin = auth(tokens["admin"])
    problem(
        client.post(
            "/api/v1/webhooks",
            headers=admin,
            json={"url": "https://93.184.215.14:0/h", "events": ["alarm.raised"]},
        ),
        422,
        "webhook-url-refused",
    )
    made = client.post(
        "/api/v1/webhooks",
        headers=admin,
        json={"url": "https://93.184.215.14/h", "events": ["alarm.raised"]},
    )
    assert made.status_code == 201, made.text
    url = f"/api/v1/webhooks/{made.json()['id']}"
    r = client.patch(url, headers=admin, json={"url": "https://1.1.1.1/new"})
    assert r.status_code == 200 and r.json()["url"] == "https://1.1.1.1/new", r.text
    for bad in (
        "http://127.0.0.1/x",
        "http://169.254.169.254/latest",
        "https://1.1.1.1:0/x",
        "ftp://1.1.1.1/",
    ):
        r = client.patch(url, headers=admin, json={"url": bad})
        problem(r, 422, "webhook-url-refused")
    assert client.get(url, headers=admin).json()["url"] == "https://1.1.1.1/new"


# 17 --------------------------------------------------------------------------------------


def test_17_head_is_answered_on_get_routes(
    client: TestClient, tokens: dict[str, str], world: dict[str, int]
) -> None:
    op = auth(tokens["operator"])
    for path in (
        "/api/v1/tubes",
        f"/api/v1/segments/{world['segment']}",
        f"/api/v1/scans/{world['scan']}/file",
        "/dashboard/",
    ):
        got = client.get(path, headers=op)
        head = client.head(path, headers=op)
        assert head.status_code == got.status_code == 200, (path, head.status_code)
        assert head.content == b""
        assert head.headers["content-type"] == got.headers["content-type"]
    assert client.head("/api/v1/tubes").status_code == 401
    assert client.head("/api/v1/health").status_code in (200, 503)
