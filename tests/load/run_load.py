"""Load: concurrent large uploads and movers streaming at once, against one API process and one
worker, on both deployments (embedded; PostgreSQL + Redis). Loopback only, bounded in count
and time.

    python -m tests.load.run_load                  # make load: 50 x 25 MB uploads, 5 movers
    python -m tests.load.run_load --uploads 6 --size-mb 2 --movers 1 --modes embedded

Checks that none is lost and none doubled (every upload a scan of its own segment, each run's
segments stored once), and prints p50 / p95 latencies and the error count per deployment.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import tempfile
import threading
import time
import uuid
from dataclasses import asdict, dataclass, field
from pathlib import Path

import httpx
import numpy as np

from tests.backend.stack import Stack, auth, make_stack, start_worker
from tests.faults.test_faults import running

SEGMENTS = (("S1", 0.5, 5.5), ("S2", 5.5, 10.5))
"""The movers' tube: two segments of a 13 m simulated corridor."""


@dataclass
class Figures:
    mode: str
    uploads: int
    upload_mb: float
    movers: int
    upload_p50_s: float = 0.0
    upload_p95_s: float = 0.0
    upload_max_s: float = 0.0
    run_p50_s: float = 0.0
    run_p95_s: float = 0.0
    errors: int = 0
    error_samples: list[str] = field(default_factory=list)
    wall_s: float = 0.0
    scans_stored: int = 0
    run_segments_stored: int = 0


def pcd_of_size(size_mb: float, seed: int) -> bytes:
    """A valid binary PCD of about ``size_mb`` MB, different for every seed."""
    n = int(size_mb * 1e6 / 12)
    rng = np.random.default_rng(seed)
    points = rng.normal(0.0, 1.0, (n, 3)).astype(np.float32)
    head = (
        "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
        f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 1.2 1 0 0 0\nPOINTS {n}\nDATA binary\n"
    )
    return head.encode() + points.tobytes()


def _percentile(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else 0.0


def run_mode(mode: str, uploads: int, size_mb: float, movers: int, root: Path) -> Figures:
    figures = Figures(mode, uploads, size_mb, movers)
    with make_stack(mode, root / mode) as base:
        env = {
            "TUBEWATCH_MAX_UPLOAD_BYTES": str(int(size_mb * 1e6) + 10_000_000),
            "TUBEWATCH_AUTO_COMPARE": "0",  # the load is ingest; comparisons are the worker's
        }
        stack = Stack(base.mode, base.settings, {**base.env, **env}, base.data_dir)
        admin, mover, operator = (stack.token(r) for r in ("admin", "mover", "operator"))
        worker = start_worker(stack)
        try:
            with running(stack) as api:
                _load(api.base, stack, admin, mover, operator, figures)
        finally:
            worker.stop()
    return figures


def _load(base: str, stack: Stack, admin: str, mover: str, operator: str, fig: Figures) -> None:
    from apps.mover import stream_simulated
    from tubewatch.simulate import MoverParams, SceneParams

    with httpx.Client(base_url=base, headers=auth(admin), timeout=120) as http:
        tube = http.post("/api/v1/tubes", json={"name": f"load-{uuid.uuid4().hex[:6]}"}).json()
        segments = [
            http.post(
                f"/api/v1/tubes/{tube['id']}/segments",
                json={
                    "name": f"U{i:02d}",
                    "chainage_start_m": 10.0 * i,
                    "chainage_end_m": 10.0 * i + 5,
                },
            ).json()["id"]
            for i in range(fig.uploads)
        ]
        mover_tubes = []
        for _ in range(fig.movers):
            t = http.post("/api/v1/tubes", json={"name": f"run-{uuid.uuid4().hex[:6]}"}).json()
            for name, start, end in SEGMENTS:
                http.post(
                    f"/api/v1/tubes/{t['id']}/segments",
                    json={"name": name, "chainage_start_m": start, "chainage_end_m": end},
                )
            mover_tubes.append(t["id"])
    base_file = pcd_of_size(fig.upload_mb, 0)
    latencies: list[float] = []
    errors: list[str] = []
    lock = threading.Lock()
    start = threading.Event()

    def one_upload(i: int) -> None:
        content = bytearray(base_file)
        tail = np.array([1000.0 + i, 0.0, 0.0], dtype=np.float32).tobytes()
        content[-12:] = tail  # a different last point: a different file
        start.wait()
        t0 = time.monotonic()
        try:
            with httpx.Client(base_url=base, headers=auth(mover), timeout=600) as c:
                r = c.post(
                    f"/api/v1/segments/{segments[i]}/scans",
                    files={"file": (f"load-{i}.pcd", bytes(content), "application/octet-stream")},
                    data={"kind": "reference"},
                )
            ok = r.status_code == 201
            detail = "" if ok else f"upload {i}: {r.status_code} {r.text[:200]}"
        except httpx.HTTPError as exc:
            ok, detail = False, f"upload {i}: {type(exc).__name__}: {exc}"
        with lock:
            latencies.append(time.monotonic() - t0)
            if not ok:
                errors.append(detail)

    run_times: list[float] = []
    run_ids: list[str] = []

    def movers() -> None:
        async def all_runs() -> None:
            async def one(i: int, tube_id: int) -> None:
                t0 = time.monotonic()
                try:
                    result = await stream_simulated(
                        base,
                        mover,
                        str(tube_id),
                        scene=SceneParams(kind="corridor", length_m=13.0),
                        mover=MoverParams(speed_mps=1.0),
                        seed=i,
                        ack_timeout_s=60.0,
                        backoff_initial_s=0.2,
                    )
                    run_ids.append(result.run_id)
                except Exception as exc:
                    with lock:
                        errors.append(f"mover {i}: {type(exc).__name__}: {exc}")
                run_times.append(time.monotonic() - t0)

            await asyncio.gather(*(one(i, t) for i, t in enumerate(mover_tubes)))

        start.wait()
        asyncio.run(all_runs())

    threads = [threading.Thread(target=one_upload, args=(i,)) for i in range(fig.uploads)]
    threads.append(threading.Thread(target=movers))
    for t in threads:
        t.start()
    began = time.monotonic()
    start.set()
    for t in threads:
        t.join(1800)
    fig.wall_s = time.monotonic() - began
    fig.upload_p50_s, fig.upload_p95_s = _percentile(latencies, 50), _percentile(latencies, 95)
    fig.upload_max_s = max(latencies, default=0.0)
    fig.run_p50_s, fig.run_p95_s = _percentile(run_times, 50), _percentile(run_times, 95)

    from backend.models import Scan

    # None lost, none doubled: one scan per upload segment, each run's segments once.
    for seg in segments:
        n = stack.count(Scan, Scan.segment_id == seg)
        if n != 1:
            errors.append(f"segment {seg}: {n} scans (expected 1)")
    fig.scans_stored = stack.count(Scan, Scan.segment_id.in_(segments))
    for run_id in run_ids:
        n = stack.count(Scan, Scan.mover_run_id == run_id)
        fig.run_segments_stored += n
        if n != len(SEGMENTS):
            errors.append(f"run {run_id}: {n} segments stored (expected {len(SEGMENTS)})")
    if len(run_ids) != fig.movers:
        errors.append(f"{fig.movers - len(run_ids)} mover runs did not finish")
    fig.errors = len(errors)
    fig.error_samples = errors[:10]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--uploads", type=int, default=50)
    parser.add_argument("--size-mb", type=float, default=25.0)
    parser.add_argument("--movers", type=int, default=5)
    parser.add_argument("--modes", default="embedded,postgres")
    parser.add_argument("--json", type=Path, default=None, help="write the figures here")
    args = parser.parse_args(argv)
    results = []
    with tempfile.TemporaryDirectory(prefix="tw-load-") as tmp:
        for mode in args.modes.split(","):
            fig = run_mode(mode, args.uploads, args.size_mb, args.movers, Path(tmp))
            results.append(fig)
            print(
                f"{mode}: {fig.uploads} x {fig.upload_mb:g} MB uploads p50 {fig.upload_p50_s:.2f} "
                f"s p95 {fig.upload_p95_s:.2f} s max {fig.upload_max_s:.2f} s; {fig.movers} "
                f"movers p50 {fig.run_p50_s:.1f} s p95 {fig.run_p95_s:.1f} s; errors "
                f"{fig.errors}; scans {fig.scans_stored}, run segments "
                f"{fig.run_segments_stored}; wall {fig.wall_s:.0f} s",
                flush=True,
            )
            for sample in fig.error_samples:
                print(f"  {sample}", flush=True)
    if args.json:
        args.json.write_text(json.dumps([asdict(f) for f in results], indent=1))
    return 0 if all(f.errors == 0 for f in results) else 1


if __name__ == "__main__":
    with contextlib.suppress(KeyboardInterrupt):
        raise SystemExit(main())
