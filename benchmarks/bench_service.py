"""Service benchmark: worker scaling, upload throughput, upload-to-done latency.

1. The same N segments compared with 1 and then with 2 worker processes: comparisons per hour
   and the throughput ratio, on the small pair (4 m, about 0.25 M points a scan) or, with
   ``--scaling-pair large``, on the 1.8M-point pair of part 3. Each set of workers first
   compares a small pair once per worker, untimed, so no timed job pays a worker's start.
2. Upload of a 25 MB PCD scan over HTTP (streamed, hashed, validated, stored): MB/s.
3. A 1.8M-point simulated pair: time from the comparison upload to the job being done, with
   each worker count of ``--latency-workers`` (default 1; ``1 2``: one, then two workers).

Runs on PostgreSQL + Redis when DATABASE_URL and REDIS_URL are set (a fresh database, dropped
afterwards), else on the embedded default in a temp folder. ``python -m benchmarks.bench_service
[--segments N] [--only scaling upload latency] [--scaling-pair small|large] [--latency-workers
1 2] [--out FILE]`` prints the figures as JSON (and writes them to FILE); ``run()`` returns them.
"""

from __future__ import annotations

import json
import math
import os
import socket
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path
from typing import Any

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class _Deployment:
    """A fresh deployment: its env, a served API and any number of worker processes."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.env = {k: v for k, v in os.environ.items() if not k.startswith("TUBEWATCH_")}
        self.env.update(
            TUBEWATCH_DATA_DIR=str(tmp / "data"),
            TUBEWATCH_QUEUE_NAME=f"tw-bench-{uuid.uuid4().hex[:8]}",
            TUBEWATCH_AUTO_COMPARE="1",
            TUBEWATCH_MAX_UPLOAD_BYTES=str(1 << 30),
        )
        self.db_name = None
        if os.environ.get("DATABASE_URL") and os.environ.get("REDIS_URL"):
            import sqlalchemy as sa
            from sqlalchemy.engine import make_url

            admin = make_url(os.environ["DATABASE_URL"]).set(drivername="postgresql+psycopg")
            self.db_name = f"tw_bench_{uuid.uuid4().hex[:8]}"
            self.admin = sa.create_engine(admin, isolation_level="AUTOCOMMIT")
            with self.admin.connect() as c:
                c.execute(sa.text(f'CREATE DATABASE "{self.db_name}"'))
            self.env["DATABASE_URL"] = admin.set(database=self.db_name).render_as_string(False)
            self.env["TUBEWATCH_REDIS_KEY_PREFIX"] = self.env["TUBEWATCH_QUEUE_NAME"] + ":"
        else:
            self.env.pop("DATABASE_URL", None)
            self.env.pop("REDIS_URL", None)
        self.mode = "postgres+redis" if self.db_name else "embedded (sqlite + local broker)"
        self._run(["migrate"])
        self.admin_token = self._run(["token", "create", "--role", "admin"]).strip().split()[-1]
        self.port = _free_port()
        self.base = f"http://127.0.0.1:{self.port}"
        self.api = subprocess.Popen(
            [sys.executable, "-m", "backend.cli", "serve", "--port", str(self.port), "--no-viewer"]
            + ["--workers", "0", "--no-migrate"],
            env=self.env, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )  # fmt: skip
        self.workers: list[subprocess.Popen[bytes]] = []
        self._wait(lambda h: h["status"] == "ok")

    def _run(self, args: list[str]) -> str:
        out = subprocess.run(
            [sys.executable, "-m", "backend.cli", *args],
            env=self.env, cwd=ROOT, capture_output=True, text=True, check=True,
        )  # fmt: skip
        return out.stdout

    def _wait(self, ok: Any, timeout_s: float = 120.0) -> None:
        # The worker count is in an admin's answer only (anyone else gets the status).
        admin = {"Authorization": f"Bearer {self.admin_token}"}
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                answer = httpx.get(f"{self.base}/api/v1/health", headers=admin, timeout=2)
                if ok(answer.json()):
                    return
            except (httpx.HTTPError, ValueError):
                pass
            time.sleep(0.2)
        raise TimeoutError("the deployment did not become ready")

    def set_workers(self, n: int) -> None:
        while len(self.workers) > n:
            w = self.workers.pop()
            w.terminate()
            w.wait(60)
        while len(self.workers) < n:
            host = f"bench-{uuid.uuid4().hex[:6]}@%h"
            self.workers.append(
                subprocess.Popen(
                    [sys.executable, "-m", "worker", "--concurrency", "1", "--hostname", host],
                    env=self.env,
                    cwd=ROOT,
                    stdout=subprocess.DEVNULL,
                    stderr=subprocess.DEVNULL,
                )  # fmt: skip
            )
        self._wait(lambda h: h["workers"] == n)

    def close(self) -> None:
        """Stop the workers and the API, drop the database and this run's Redis keys, even when
        a step before fails (a process or database left behind would outlive the run)."""
        try:
            for w in self.workers:
                w.terminate()
            for w in self.workers:
                w.wait(60)
            self.workers.clear()
        finally:
            self.api.terminate()
            self.api.wait(60)
            if self.db_name:
                import redis
                import sqlalchemy as sa

                with self.admin.connect() as c:
                    c.execute(sa.text(f'DROP DATABASE IF EXISTS "{self.db_name}" WITH (FORCE)'))
                self.admin.dispose()
                client = redis.Redis.from_url(self.env["REDIS_URL"])
                prefix = self.env["TUBEWATCH_REDIS_KEY_PREFIX"]
                for key in client.scan_iter(match=f"{prefix}*", count=1000):
                    client.delete(key)
                client.close()


def _simulated_pair(out: Path, length_m: float, pulse_rate_hz: float, seed: int) -> dict:
    from tubewatch.io import write_point_cloud
    from tubewatch.simulate import (
        Change,
        Part,
        SceneParams,
        SensorParams,
        SimulationParams,
        simulate_pair,
        write_pair,
    )

    tool = Part(
        name="dropped_tool", category="object", centre_m=(length_m / 2 + 0.2, 0.3, 0.05),
        size_m=(0.1, 0.08, 0.1),
    )  # fmt: skip
    params = SimulationParams(
        scene=SceneParams(kind="corridor", length_m=length_m),
        sensor=SensorParams(pulse_rate_hz=pulse_rate_hz),
        changes=(Change(kind="add", part=tool),),
        seed=seed,
    )
    pair = simulate_pair(params)
    files = write_pair(pair, out, lambda p, c: write_point_cloud(p, c))
    return {"reference": files.reference, "comparison": files.comparison, "truth": pair.truth}


class _Client:
    def __init__(self, dep: _Deployment) -> None:
        self.http = httpx.Client(base_url=dep.base, timeout=600)
        admin = {"Authorization": f"Bearer {dep.admin_token}"}
        self.admin = admin
        self.mover = self._token("mover")
        self.op = self._token("operator")

    def _token(self, role: str) -> dict[str, str]:
        r = self.http.post("/api/v1/tokens", headers=self.admin, json={"role": role})
        return {"Authorization": f"Bearer {r.json()['token']}"}

    def segment(self, tube_id: int, name: str, start: float) -> int:
        r = self.http.post(
            f"/api/v1/tubes/{tube_id}/segments", headers=self.admin,
            json={"name": name, "chainage_start_m": start, "chainage_end_m": start + 50.0},
        )  # fmt: skip
        return int(r.json()["id"])

    def upload(self, segment_id: int, path: Path, kind: str) -> dict:
        with path.open("rb") as f:
            r = self.http.post(
                f"/api/v1/segments/{segment_id}/scans", headers=self.mover,
                files={"file": (path.name, f)}, data={"kind": kind},
            )  # fmt: skip
        if r.status_code not in (200, 201):
            raise RuntimeError(r.text)
        return r.json()

    def wait(self, ids: list[int], timeout_s: float = 1800.0) -> list[dict]:
        deadline = time.monotonic() + timeout_s
        pending, done = set(ids), {}
        while pending:
            for cid in sorted(pending):
                job = self.http.get(f"/api/v1/comparisons/{cid}", headers=self.op).json()
                if job["status"] in ("done", "failed"):
                    done[cid] = job
                    pending.discard(cid)
            if time.monotonic() > deadline:
                raise TimeoutError(f"comparisons {sorted(pending)} not done")
            time.sleep(0.1)
        return [done[i] for i in ids]


def _warm_workers(cl: _Client, warm: dict[str, int], n: int) -> int:
    """One untimed comparison of the small pair per worker (a fresh worker imports and loads
    what the first job needs); how many of them ran at the same moment (n when each worker
    took one)."""
    ids = [
        cl.http.post(
            f"/api/v1/segments/{warm['segment']}/comparisons",
            headers=cl.op,
            json={"scan_id": warm["scan"]},
        ).json()["id"]
        for _ in range(n)
    ]
    jobs = cl.wait(ids + [warm["queued"]] if warm["queued"] else ids)
    return _max_overlap(jobs[:n])


def _warm_segment(cl: _Client, pair: dict[str, Any]) -> dict[str, int]:
    """A segment holding the small pair, for the workers' warm-up comparisons. Its upload
    queues a comparison that the first worker runs (none may be running yet)."""
    tube = cl.http.post("/api/v1/tubes", headers=cl.admin, json={"name": "warm-up"}).json()["id"]
    seg = cl.segment(tube, "W", 0.0)
    cl.upload(seg, pair["reference"], "reference")
    scan = cl.upload(seg, pair["comparison"], "comparison")
    queued = scan["comparison"]["id"] if scan["comparison"] else 0
    return {"segment": seg, "scan": scan["id"], "queued": queued}


def _job_seconds(jobs: list[dict[str, Any]]) -> dict[str, float]:
    """Medians over the jobs: queued to started, started to finished, the pipeline's total."""
    from datetime import datetime

    def t(job: dict[str, Any], key: str) -> datetime:
        return datetime.fromisoformat(job[key])

    waits = [(t(j, "started_at") - t(j, "created_at")).total_seconds() for j in jobs]
    runs = [(t(j, "finished_at") - t(j, "started_at")).total_seconds() for j in jobs]
    totals = [float((j["timings_s"] or {}).get("total", float("nan"))) for j in jobs]
    return {
        "queued_s_median": round(float(np.median(waits)), 2),
        "run_s_median": round(float(np.median(runs)), 2),
        "pipeline_total_s_median": round(float(np.median(totals)), 2),
    }


def _scaling(
    dep: _Deployment, cl: _Client, pair: dict, n_segments: int, warm: dict[str, int]
) -> dict:
    tube = cl.http.post("/api/v1/tubes", headers=cl.admin, json={"name": "scaling"}).json()["id"]
    segments = [cl.segment(tube, f"S{k:02d}", 50.0 * k) for k in range(n_segments)]
    dep.set_workers(1)
    scans = []
    for seg in segments:
        cl.upload(seg, pair["reference"], "reference")
        scans.append(cl.upload(seg, pair["comparison"], "comparison"))
    cl.wait([s["comparison"]["id"] for s in scans if s["comparison"]])  # drained, warm
    out: dict[str, Any] = {
        "segments": n_segments,
        "points_per_scan": pair["truth"]["n_points"],
        "comparison_file_mb": round(pair["comparison"].stat().st_size / 1e6, 1),
    }
    for n_workers in (1, 2):
        dep.set_workers(n_workers)
        overlap = _warm_workers(cl, warm, n_workers)
        load = [round(v, 2) for v in os.getloadavg()]
        t0 = time.perf_counter()
        ids = [
            cl.http.post(
                f"/api/v1/segments/{seg}/comparisons", headers=cl.op, json={"scan_id": s["id"]}
            ).json()["id"]
            for seg, s in zip(segments, scans, strict=True)
        ]
        jobs = cl.wait(ids)
        elapsed = time.perf_counter() - t0
        assert all(j["status"] == "done" for j in jobs), [j["error"] for j in jobs]
        out[f"workers_{n_workers}"] = {
            "elapsed_s": round(elapsed, 2),
            "comparisons_per_min": round(60.0 * n_segments / elapsed, 2),
            "comparisons_per_hour": round(3600.0 * n_segments / elapsed, 1),
            "max_concurrent_jobs": _max_overlap(jobs),
            "warm_up_concurrent_jobs": overlap,
            "anomalies": [j["anomaly_count"] for j in jobs],
            **_job_seconds(jobs),
            "load_average_at_start": load,
            "load_average_at_end": [round(v, 2) for v in os.getloadavg()],
        }
    out["throughput_ratio_2_vs_1"] = round(
        out["workers_2"]["comparisons_per_min"] / out["workers_1"]["comparisons_per_min"], 2
    )
    return out


def _max_overlap(jobs: list[dict]) -> int:
    """How many jobs ran at the same moment at most (from their started/finished times)."""
    from datetime import datetime

    events = []
    for j in jobs:
        events.append((datetime.fromisoformat(j["started_at"]), 1))
        events.append((datetime.fromisoformat(j["finished_at"]), -1))
    running = peak = 0
    for _, step in sorted(events, key=lambda e: (e[0], e[1])):
        running += step
        peak = max(peak, running)
    return peak


def _big_scan(pair: dict, out: Path, target_bytes: int = 25_000_000) -> Path:
    """A valid PCD of ~25 MB (xyz float32): the simulated points, repeated with jitter."""
    from tubewatch.io import read_point_cloud, write_point_cloud
    from tubewatch.scan.types import PointCloud

    pts = read_point_cloud(pair["reference"]).finite().points
    n = math.ceil(target_bytes / 12)
    rng = np.random.default_rng(0)
    reps = np.concatenate([pts] * math.ceil(n / len(pts)))[:n]
    reps = reps + rng.normal(0, 0.001, reps.shape).astype(np.float32)
    path = out / "big.pcd"
    write_point_cloud(path, PointCloud(reps.astype(np.float32)))
    return path


def _upload_rate(cl: _Client, big: Path) -> dict:
    tube = cl.http.post("/api/v1/tubes", headers=cl.admin, json={"name": "upload"}).json()["id"]
    size_mb = big.stat().st_size / 1e6
    times = []
    for k in range(3):
        seg = cl.segment(tube, f"U{k}", 50.0 * k)
        t0 = time.perf_counter()
        cl.upload(seg, big, "reference")
        times.append(time.perf_counter() - t0)
    best = min(times)
    return {
        "size_mb": round(size_mb, 1),
        "seconds": [round(t, 2) for t in times],
        "mb_per_s_best": round(size_mb / best, 1),
        "mb_per_s_median": round(size_mb / sorted(times)[1], 1),
        "note": "HTTP over loopback, streamed to disk, sha256, strict PCD parse, DB row",
    }


def _latency(
    dep: _Deployment, cl: _Client, pair: dict, warm: dict[str, int], n_workers: int = 1
) -> dict:
    dep.set_workers(n_workers)
    _warm_workers(cl, warm, n_workers)
    load = [round(v, 2) for v in os.getloadavg()]
    tube = cl.http.post(
        "/api/v1/tubes", headers=cl.admin, json={"name": f"latency-{n_workers}"}
    ).json()["id"]
    seg = cl.segment(tube, "L1", 0.0)
    cl.upload(seg, pair["reference"], "reference")
    t0 = time.perf_counter()
    scan = cl.upload(seg, pair["comparison"], "comparison")
    t_uploaded = time.perf_counter() - t0
    (job,) = cl.wait([scan["comparison"]["id"]])
    total = time.perf_counter() - t0
    return {
        "workers": n_workers,
        "points": pair["truth"]["n_points"],
        "comparison_file_mb": round(pair["comparison"].stat().st_size / 1e6, 1),
        "status": job["status"],
        "upload_s": round(t_uploaded, 2),
        "upload_to_done_s": round(total, 2),
        "pipeline_s": {k: round(v, 2) for k, v in (job["timings_s"] or {}).items()},
        "anomalies": job["anomaly_count"],
        "load_average_at_start": load,
        "load_average_at_end": [round(v, 2) for v in os.getloadavg()],
    }


PARTS = ("scaling", "upload", "latency")
SCALING_PAIRS = ("small", "large")


def run(
    n_segments: int = 6,
    parts: tuple[str, ...] = PARTS,
    scaling_pair: str = "small",
    latency_workers: tuple[int, ...] = (1,),
) -> dict:
    """The figures named in ``parts`` (see the module docstring). ``scaling_pair``: "small"
    (4 m) or "large" (the 1.8M-point pair of the latency part); ``latency_workers``: the worker
    counts upload-to-done is measured with (1 is reported as ``latency_1_8M``)."""
    if scaling_pair not in SCALING_PAIRS:
        raise ValueError(f"scaling_pair must be one of {SCALING_PAIRS}, got {scaling_pair!r}")
    results: dict[str, Any] = {"cpu_count": os.cpu_count()}
    results["load_average_at_start"] = [round(v, 2) for v in os.getloadavg()]
    with tempfile.TemporaryDirectory(prefix="tw-bench-") as d:
        tmp = Path(d)
        small = _simulated_pair(tmp / "small", 4.0, 36_000.0, seed=3)
        large = None
        if "latency" in parts or scaling_pair == "large":
            large = _simulated_pair(tmp / "large", 14.4, 75_000.0, seed=4)
        dep = _Deployment(tmp)
        results["mode"] = dep.mode
        try:
            cl = _Client(dep)
            warm = _warm_segment(cl, small)
            if "scaling" in parts:
                pair = large if scaling_pair == "large" and large else small
                results["scaling"] = {
                    "pair": scaling_pair,
                    **_scaling(dep, cl, pair, n_segments, warm),
                }
            if "upload" in parts:
                results["upload"] = _upload_rate(cl, _big_scan(small, tmp))
            if "latency" in parts and large:
                for n in latency_workers:
                    key = "latency_1_8M" if n == 1 else f"latency_1_8M_workers_{n}"
                    results[key] = _latency(dep, cl, large, warm, n)
        finally:
            dep.close()
    results["load_average_at_end"] = [round(v, 2) for v in os.getloadavg()]
    results["markdown"] = markdown(results)
    return results


def markdown(results: dict[str, Any]) -> str:
    """The figures as a short report (``make bench``'s report.md)."""
    lines = [f"## Service ({results.get('mode', '-')}, {results['cpu_count']} CPUs)", ""]
    sc = results.get("scaling")
    if sc:
        pts = sc["points_per_scan"]
        lines.append(
            f"- Worker scaling, {sc['segments']} segments, {sc['pair']} pair "
            f"({pts['comparison'] / 1e6:.2f} M points a scan):"
        )
        for n in (1, 2):
            w = sc[f"workers_{n}"]
            lines.append(
                f"  - {n} worker(s): {w['comparisons_per_hour']:.0f} comparisons per hour "
                f"({w['elapsed_s']:.1f} s), at most {w['max_concurrent_jobs']} at once; per job "
                f"{w['run_s_median']:.1f} s started to finished (pipeline "
                f"{w['pipeline_total_s_median']:.1f} s), median wait {w['queued_s_median']:.1f} "
                f"s; load {w['load_average_at_start']} -> {w['load_average_at_end']}"
            )
        lines.append(f"  - throughput 2 workers / 1: {sc['throughput_ratio_2_vs_1']:.2f}")
    up = results.get("upload")
    if up:
        lines.append(
            f"- Upload of {up['size_mb']} MB: {up['mb_per_s_median']} MB/s median "
            f"({up['mb_per_s_best']} best)"
        )
    for key, lat in results.items():
        if key.startswith("latency_1_8M"):
            lines.append(
                f"- Upload to done, {lat['points']['comparison'] / 1e6:.2f} M points, "
                f"{lat['workers']} worker(s): {lat['upload_to_done_s']:.1f} s (upload "
                f"{lat['upload_s']:.1f} s, pipeline {lat['pipeline_s'].get('total', 0):.1f} s), "
                f"{lat['status']}, {lat['anomalies']} anomalies; load "
                f"{lat['load_average_at_start']} -> {lat['load_average_at_end']}"
            )
    lines += [
        "",
        f"Load average {results['load_average_at_start']} at the start, "
        f"{results['load_average_at_end']} at the end.",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    import argparse

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--segments", type=int, default=6)
    parser.add_argument("--only", nargs="+", choices=PARTS, default=list(PARTS))
    parser.add_argument(
        "--scaling-pair",
        choices=SCALING_PAIRS,
        default="small",
        help="the pair worker scaling uses",
    )
    parser.add_argument(
        "--latency-workers", type=int, nargs="+", default=[1], help="worker counts for latency"
    )
    parser.add_argument("--out", type=Path, help="also write the JSON results here")
    args = parser.parse_args(argv)
    results = run(args.segments, tuple(args.only), args.scaling_pair, tuple(args.latency_workers))
    text = json.dumps(results, indent=2)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
