"""Stream benchmark: sustained ingest of one API process, and segment-end-to-comparison latency.

1. Ingest: a simulated corridor run (75 kHz, 20 Hz, 1 m/s) streamed unpaced over a loopback
   WebSocket into one ``tubewatch serve`` process (journal fsync'd per ACK, assembly, cutting into
   15 m segments, each stored as a scan). Beams per second from the first frame to the ACK of
   END_OF_RUN; the sensor fires 75,000 a second (half of them inside its 180 deg field of view,
   which is what is streamed), the goal is 20 times 75,000. The mover client runs
   on the same machine and shares its cores.
2. Latency: a second run of a 17 m corridor with pillar_10 moved 10 cm, streamed at real time
   into a tube whose 15 m segment [0.5, 15.5] m has the first run as reference. From the moment
   the stream passes the segment's far end to the comparison being done. The server cuts the
   segment once the data is ``SEGMENT_OVERLAP_M`` past the end (0.5 s at 1 m/s, included) and
   records ``cut_at``; the worker records ``finished_at``. The alarm webhook is not included
   (another part of the service); this stops at "comparison done".

Embedded default (SQLite + local broker) unless DATABASE_URL and REDIS_URL are set.
``python -m benchmarks.bench_stream [--quick]`` prints JSON; ``run()`` returns it.
"""

from __future__ import annotations

import asyncio
import json
import tempfile
import time
from datetime import datetime
from pathlib import Path
from typing import Any

import httpx

from benchmarks.bench_service import _Deployment

SENSOR_BEAMS_PER_S = 75_000.0
GOAL_FACTOR = 20.0


def _auth(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def _tube(http: httpx.Client, admin: str, name: str, segments: list[tuple[float, float]]) -> int:
    tube = http.post("/api/v1/tubes", headers=_auth(admin), json={"name": name})
    tube.raise_for_status()
    for i, (start, end) in enumerate(segments):
        http.post(
            f"/api/v1/tubes/{tube.json()['id']}/segments",
            headers=_auth(admin),
            json={"name": f"S{i:02d}", "chainage_start_m": start, "chainage_end_m": end},
        ).raise_for_status()
    return int(tube.json()["id"])


def _simulate(length_m: float, seed: int, changes: tuple = ()) -> Any:
    from tubewatch.simulate import MoverParams, SceneParams, SensorParams, simulate_run

    scene = SceneParams(kind="corridor", length_m=length_m)
    return simulate_run(scene, SensorParams(), MoverParams(speed_mps=1.0), seed, changes=changes)


def _stream(base: str, token: str, tube_id: int, run: Any, speed: float | None) -> Any:
    from apps.mover import header_for_simulation, stream_run

    header = header_for_simulation(run, tube_id=str(tube_id))
    return asyncio.run(
        stream_run(base, token, str(tube_id), run.lines, run.odometry, header, speed_factor=speed)
    )


def _ingest(dep: _Deployment, http: httpx.Client, tokens: dict[str, str], quick: bool) -> dict:
    length = 17.0 if quick else 62.0
    run = _simulate(length, seed=11)
    beams = sum(len(line.ranges_m) for line in run.lines)
    segments = [(15.0 * i, 15.0 * (i + 1)) for i in range(int((length - 1.0) // 15.0))]
    tube = _tube(http, dep.admin_token, "ingest", segments)
    result = _stream(dep.base, tokens["mover"], tube, run, None)
    state = http.get(f"/api/v1/runs/{result.run_id}", headers=_auth(tokens["operator"])).json()
    rate = beams / result.duration_s
    return {
        "server_path_in_process": _server_path(run),
        "run_length_m": length,
        "beams": beams,
        "assembled_points": state["points"],
        "stream_s": round(result.duration_s, 3),
        "beams_per_s": round(rate),
        "assembled_points_per_s": round(state["points"] / result.duration_s),
        "megabytes_per_s": round(result.bytes_sent / result.duration_s / 1e6, 1),
        "segments_stored": state["segments_done"],
        "goal_beams_per_s": SENSOR_BEAMS_PER_S * GOAL_FACTOR,
        "goal_met": rate >= SENSOR_BEAMS_PER_S * GOAL_FACTOR,
    }


def _server_path(run: Any) -> dict:
    """The same ingest without the network and the client: decode, validate, journal (fsync),
    assemble, cut and store, in this process, to tell the server's cost from the link's."""
    from apps.mover import encode_run, header_for_simulation
    from backend.cli import create_admin_token
    from backend.core.context import ServiceContext
    from backend.core.db import migrate
    from backend.core.settings import Settings
    from backend.models import Segment, Tube
    from backend.services.stream import RunRegistry
    from tubewatch.scan.protocol import decode_frame

    with tempfile.TemporaryDirectory(prefix="tw-bench-path-") as tmp:
        settings = Settings(data_dir=Path(tmp), database_url=None, redis_url=None)
        migrate(settings)
        create_admin_token(settings, "mover")
        ctx = ServiceContext.create(settings)
        try:
            with ctx.sessions() as session:
                tube = Tube(name="path")
                session.add(tube)
                session.flush()
                for i in range(4):
                    session.add(
                        Segment(tube_id=tube.id, name=f"S{i}", chainage_start_m=15.0 * i,
                                chainage_end_m=15.0 * (i + 1))
                    )  # fmt: skip
                session.commit()
                tube_id = tube.id
            frames = list(encode_run(run.lines, run.odometry))
            header = header_for_simulation(run, tube_id=str(tube_id))
            registry = RunRegistry()
            started = time.perf_counter()
            with registry.lock(ctx, header.run_id):
                ingest = registry.open(ctx, header, 1)
                validator = ingest.new_connection_validator()
                raw: list[bytes] = []
                decoded: list[Any] = []
                for data in frames:
                    frame = decode_frame(data)
                    if validator.check(frame):
                        raw.append(data)
                        decoded.append(frame)
                    if len(raw) >= 2000:
                        ingest.commit(raw, decoded, validator.state)
                        raw, decoded = [], []
                ingest.commit(raw, decoded, validator.state)
            elapsed = time.perf_counter() - started
        finally:
            ctx.close()
    beams = sum(len(line.ranges_m) for line in run.lines)
    return {"seconds": round(elapsed, 3), "beams_per_s": round(beams / elapsed)}


def _latency(dep: _Deployment, http: httpx.Client, tokens: dict[str, str], quick: bool) -> dict:
    from backend.services.stream import SEGMENT_OVERLAP_M
    from tubewatch.simulate import Change

    end = 5.5 if quick else 15.5
    length = end + 1.5
    tube = _tube(http, dep.admin_token, "latency", [(0.5, end)])
    _stream(dep.base, tokens["mover"], tube, _simulate(length, seed=0), None)
    moved = (Change(kind="move", target="pillar_10", displacement_m=(0.0, 0.1, 0.0)),)
    started = time.monotonic()
    result = _stream(dep.base, tokens["mover"], tube, _simulate(length, 1, moved), 1.0)
    op = _auth(tokens["operator"])
    seg = http.get(f"/api/v1/runs/{result.run_id}", headers=op).json()["segments"][0]
    while True:
        job = http.get(f"/api/v1/comparisons/{seg['comparison_id']}", headers=op).json()
        if job["status"] in ("done", "failed") or time.monotonic() - started > 900:
            break
        time.sleep(0.1)
    cut_to_done = (
        datetime.fromisoformat(job["finished_at"]) - datetime.fromisoformat(seg["cut_at"])
    ).total_seconds()
    anomalies = http.get(f"/api/v1/comparisons/{job['id']}/anomalies", headers=op).json()
    overlap_s = SEGMENT_OVERLAP_M / 1.0  # the mover's 1 m/s
    return {
        "segment_length_m": end - 0.5,
        "segment_points": seg["points"],
        "comparison_status": job["status"],
        "anomalies": anomalies["count"],
        "overlap_travel_s": overlap_s,
        "cut_to_comparison_done_s": round(cut_to_done, 2),
        "segment_end_to_comparison_done_s": round(cut_to_done + overlap_s, 2),
        "compare_timings_s": job.get("timings_s"),
        "to": "comparison done (alarm webhook not included)",
    }


def run(quick: bool = False) -> dict[str, Any]:
    with tempfile.TemporaryDirectory(prefix="tw-bench-stream-") as tmp:
        dep = _Deployment(Path(tmp))
        try:
            dep.set_workers(1)
            with httpx.Client(base_url=dep.base, timeout=120) as http:
                tokens = {
                    role: http.post(
                        "/api/v1/tokens", headers=_auth(dep.admin_token), json={"role": role}
                    ).json()["token"]
                    for role in ("mover", "operator")
                }
                return {
                    "mode": dep.mode,
                    "quick": quick,
                    "ingest": _ingest(dep, http, tokens, quick),
                    "latency": _latency(dep, http, tokens, quick),
                }
        finally:
            dep.close()


def main(argv: list[str] | None = None) -> None:
    import argparse

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args(argv)
    print(json.dumps(run(args.quick), indent=2))


if __name__ == "__main__":
    main()
