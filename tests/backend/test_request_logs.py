"""Request ids and the API's log lines (JSON and text), on both stacks."""

from __future__ import annotations

import io
import json
import logging
import re
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from backend.api.app import create_app
from backend.core.logs import log_context, make_handler
from backend.core.settings import Settings
from tests.backend.stack import Stack, auth

HEX32 = re.compile(r"[0-9a-f]{32}")


def test_a_request_id_is_honoured_when_sane_and_made_otherwise(client: TestClient) -> None:
    sane = "client-42.retry:1"
    assert (
        client.get("/api/v1/health/live", headers={"X-Request-ID": sane}).headers["x-request-id"]
        == sane
    )
    for bad in ("two words", "x" * 129, "<script>", "-leading-dash"):
        got = client.get("/api/v1/health/live", headers={"X-Request-ID": bad}).headers
        assert HEX32.fullmatch(got["x-request-id"]), bad
    first, second = (client.get("/api/v1/nowhere").headers["x-request-id"] for _ in range(2))
    assert HEX32.fullmatch(first) and first != second  # on a 404 of no route too


@pytest.fixture()
def captured() -> Iterator[dict[str, io.StringIO]]:
    """What the JSON and the text handler of backend.core.logs write during the test."""
    root, streams = logging.getLogger(), {"json": io.StringIO(), "text": io.StringIO()}
    handlers = [make_handler("json", streams["json"]), make_handler("text", streams["text"])]
    level = root.level
    root.setLevel(logging.INFO)
    for h in handlers:
        root.addHandler(h)
    yield streams
    for h in handlers:
        root.removeHandler(h)
    root.setLevel(level)


def test_every_line_of_a_request_names_its_id_and_one_access_line_its_route(
    stack: Stack, tokens: dict[str, str], captured: dict[str, io.StringIO]
) -> None:
    app = create_app(stack.settings)

    @app.get("/probe/{n}", include_in_schema=False)
    def probe(n: int) -> dict[str, int]:  # a sync route: it runs in the thread pool
        logging.getLogger("tubewatch.probe").info("inside the route %d", n)
        return {"n": n}

    with TestClient(app) as c:
        r = c.get("/probe/7", headers={"X-Request-ID": "probe-req-1"})
        missing = c.get("/api/v1/tubes/987654", headers=auth(tokens["operator"]))
        scraped = c.get("/metrics").text
    assert r.status_code == 200 and missing.status_code == 404
    lines = [json.loads(line) for line in captured["json"].getvalue().splitlines()]
    mine = [line for line in lines if line["request_id"] == "probe-req-1"]
    assert [line["logger"] for line in mine] == ["tubewatch.probe", "tubewatch.access"], mine
    inside, access = mine
    assert inside["message"] == "inside the route 7" and inside["level"] == "INFO"
    assert access["method"] == "GET" and access["route"] == "/probe/{n}"
    assert access["path"] == "/probe/7" and access["status"] == 200
    assert 0 < access["duration_ms"] < 10_000
    assert access["message"].startswith("GET /probe/{n} 200 ") and access["ts"].endswith("+00:00")
    # The log line and the metrics come from one measurement: the app's only /probe request
    # took, in its latency histogram, the access line's duration (rounded there to 0.01 ms).
    labels = 'method="GET",route="/probe/{n}"'
    assert f'tubewatch_http_requests_total{{{labels},status="200"}} 1.0' in scraped
    assert f"tubewatch_http_request_duration_seconds_count{{{labels}}} 1.0" in scraped
    latency_sum = rf"^tubewatch_http_request_duration_seconds_sum{{{labels}}} (\S+)$"
    (sum_s,) = re.findall(latency_sum, scraped, re.M)
    assert abs(float(sum_s) * 1000.0 - access["duration_ms"]) <= 0.0051, (sum_s, access)
    rid = missing.headers["x-request-id"]
    (line,) = [x for x in lines if x["request_id"] == rid and x["logger"] == "tubewatch.access"]
    assert line["route"] == "/api/v1/tubes/{tube_id}" and line["status"] == 404
    text = captured["text"].getvalue()
    assert " INFO tubewatch.probe [req=probe-req-1 job=None] inside the route 7\n" in text


def test_log_format_is_a_setting(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("TUBEWATCH_LOG_FORMAT", "json")
    assert Settings(data_dir=tmp_path).log_format == "json"
    assert Settings(data_dir=tmp_path, _env_file=None).log_level == "INFO"
    monkeypatch.setenv("TUBEWATCH_LOG_FORMAT", "yaml")
    with pytest.raises(ValueError, match="log_format"):
        Settings(data_dir=tmp_path)


def test_a_json_line_holds_the_extra_fields_but_not_uvicorns_coloured_copy() -> None:
    stream = io.StringIO()
    logger = logging.getLogger("tubewatch.test.fields")
    handler = make_handler("json", stream)
    logger.addHandler(handler)
    try:
        with log_context(request="r-1", job=7):
            logger.warning("moved %d mm", 25, extra={"color_message": "\x1b[36mx", "n": 3})
    finally:
        logger.removeHandler(handler)
    line = json.loads(stream.getvalue())
    assert line["message"] == "moved 25 mm" and line["level"] == "WARNING"
    assert line["request_id"] == "r-1" and line["job_id"] == 7 and line["n"] == 3
    assert "color_message" not in line
