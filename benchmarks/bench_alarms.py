"""Alarm latency: from the end of a comparison scan's upload to the alarm.raised webhook.

Each run makes a segment, uploads its reference, then a comparison scan with an obstacle (the
small ray-cast tube scene of the service tests, ~140k points); the clock starts when the upload
answer arrives and stops when a real receiver on 127.0.0.1 has the signed alarm.raised request.
A real worker process (concurrency 1) does the comparison and the delivery. ``after_done_s``
is the part after the comparison row was marked done (outbox -> queue -> attempt -> receiver).

Runs on PostgreSQL + Redis when DATABASE_URL and REDIS_URL are set (a fresh database), and on
the embedded default (SQLite + local broker) always. ``python -m benchmarks.bench_alarms
[--quick]`` prints JSON; ``run()`` returns it.
"""

from __future__ import annotations

import json
import os
import statistics
import tempfile
import time
from datetime import datetime
from pathlib import Path
from typing import Any

from fastapi.testclient import TestClient

from backend.alarms.webhooks import generate_secret, verify
from backend.api.app import create_app
from tests.backend.receiver import Receiver, with_webhook_settings
from tests.backend.scenes import tube_scan
from tests.backend.stack import (
    auth,
    cloud_bytes,
    make_segment,
    make_stack,
    start_worker,
    upload,
    wait_for_comparison,
)

SETTINGS: dict[str, Any] = dict(
    webhook_allowed_hosts="127.0.0.1",
    webhook_timeout_s=5.0,
    webhook_sweep_interval_s=5.0,  # the deployment default: delivery must not wait for it
)


def _percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    k = (len(ordered) - 1) * q
    lo, hi = int(k), min(int(k) + 1, len(ordered) - 1)
    return ordered[lo] + (ordered[hi] - ordered[lo]) * (k - lo)


def _figures(values: list[float]) -> dict[str, float]:
    return {
        "median_s": round(statistics.median(values), 3),
        "p95_s": round(_percentile(values, 0.95), 3),
        "min_s": round(min(values), 3),
        "max_s": round(max(values), 3),
    }


def _mode(mode: str, runs: int, tmp: Path) -> dict[str, Any]:
    reference = cloud_bytes(tube_scan(seed=1))
    changed = cloud_bytes(tube_scan(seed=2, changed=True, offset_m=(0.02, 0.01, -0.005)))
    with make_stack(mode, tmp) as stack, Receiver() as receiver:
        with_webhook_settings(stack, SETTINGS)
        worker = start_worker(stack)
        try:
            with TestClient(create_app(stack.settings)) as client:
                tokens = {r: stack.token(r) for r in ("mover", "operator", "admin")}
                secret = generate_secret()
                r = client.post(
                    "/api/v1/webhooks",
                    headers=auth(tokens["admin"]),
                    json={"url": receiver.plan("/hook", 200), "secret": secret,
                          "events": ["alarm.raised"]},
                )  # fmt: skip
                assert r.status_code == 201, r.text
                latencies, after_done, compare_s = [], [], []
                for i in range(runs):
                    seg = make_segment(client, tokens["admin"], start=100.0 * i, end=100.0 * i + 50)
                    upload(client, tokens["mover"], seg["id"], reference)
                    before = len(receiver.hits_for("/hook"))
                    answer = upload(client, tokens["mover"], seg["id"], changed, kind="comparison")
                    t0 = time.time()
                    assert answer.status_code == 201, answer.text
                    hit = receiver.wait_for("/hook", before + 1, 120, "alarm.raised")[-1]
                    verify(hit.headers, hit.body, secret)
                    assert json.loads(hit.body)["type"] == "alarm.raised"
                    job = wait_for_comparison(
                        client, tokens["operator"], answer.json()["comparison"]["id"]
                    )
                    finished = datetime.fromisoformat(job["finished_at"]).timestamp()
                    started = datetime.fromisoformat(job["started_at"]).timestamp()
                    latencies.append(hit.at - t0)
                    after_done.append(hit.at - finished)
                    compare_s.append(finished - started)
        finally:
            worker.stop()
    return {
        "runs": runs,
        "upload_to_webhook": _figures(latencies),
        "after_done": _figures(after_done),
        "comparison_run": _figures(compare_s),
    }


def run(quick: bool = False) -> dict:
    """Latency figures per deployment mode (3 runs when quick, else 20)."""
    runs = 3 if quick else 20
    results: dict[str, Any] = {"cpu_count": os.cpu_count(), "runs_per_mode": runs}
    modes = ["embedded"]
    if os.environ.get("DATABASE_URL") and os.environ.get("REDIS_URL"):
        modes.append("postgres")
    with tempfile.TemporaryDirectory(prefix="tw-bench-alarms-") as d:
        for mode in modes:
            results[mode] = _mode(mode, runs, Path(d) / mode)
    return results


def main(argv: list[str] | None = None) -> None:
    import argparse

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="3 runs per mode instead of 20")
    args = parser.parse_args(argv)
    print(json.dumps(run(quick=args.quick), indent=2))


if __name__ == "__main__":
    main()
