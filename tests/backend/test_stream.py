"""The mover stream end to end: a real ``tubewatch serve`` (API + Celery worker process), the
simulated mover over a real WebSocket, a TCP proxy that cuts the link once mid-run, bad frames,
and a ROS bag uploaded over REST. The corridor is 13 m, cut into two 5 m segments.
"""

from __future__ import annotations

import asyncio
import json
import os
import random
import re
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from prometheus_client.parser import text_string_to_metric_families

from apps.mover import StreamError, stream_simulated
from backend.models import Scan
from tests.backend.stack import (
    MODES,
    Stack,
    auth,
    free_port,
    make_stack,
    wait_for_comparison,
)
from tests.e2e.test_service_e2e import Served
from tubewatch.io import read_point_cloud
from tubewatch.scan.assemble import MountParams
from tubewatch.scan.protocol import (
    HEADER,
    MAGIC,
    AckFrame,
    ErrorCode,
    ErrorFrame,
    ResumeFrame,
    RunHeader,
    decode_frame,
    encode_odometry,
    encode_run_header,
    encode_scan_line,
)
from tubewatch.scan.types import ScanLine
from tubewatch.simulate import Change, MoverParams, SceneParams, SensorParams

pytestmark = pytest.mark.slow

SCENE = SceneParams(kind="corridor", length_m=13.0)  # pillar_10 at x = 6.5 m
MOVER = MoverParams(speed_mps=1.0)
MOVED = (Change(kind="move", target="pillar_10", displacement_m=(0.0, 0.1, 0.0)),)
# The runs' seeds are drawn afresh each time (printed; TW_STREAM_SEEDS="REF,CMP" repeats a
# pair): the move must be found whatever the runs' line phases, not on a chosen pair.
SEEDS = tuple(
    int(v) for v in os.environ.get("TW_STREAM_SEEDS", "").split(",") if v.strip()
) or tuple(random.SystemRandom().randrange(1_000_000) for _ in range(2))
SEGMENTS = (("S1", 0.5, 5.5), ("S2", 5.5, 10.5))
PILLAR_X_M = 6.5


class CuttingProxy:
    """A loopback TCP proxy that drops every connection once ``cut_after_bytes`` went through."""

    def __init__(self, target_port: int, cut_after_bytes: int) -> None:
        self.target_port = target_port
        self.cut_after_bytes = cut_after_bytes
        self.cuts = 0
        self.server: asyncio.Server | None = None

    async def start(self) -> int:
        self.server = await asyncio.start_server(self._handle, "127.0.0.1", 0)
        return int(self.server.sockets[0].getsockname()[1])

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        up_reader, up_writer = await asyncio.open_connection("127.0.0.1", self.target_port)
        cut = self.cuts == 0  # only the first connection is cut
        sent = 0

        async def pipe(src: asyncio.StreamReader, dst: asyncio.StreamWriter, count: bool) -> None:
            nonlocal sent
            try:
                while data := await src.read(65536):
                    dst.write(data)
                    await dst.drain()
                    if count:
                        sent += len(data)
                        if cut and sent >= self.cut_after_bytes:
                            self.cuts += 1
                            break
            except (ConnectionError, OSError):
                pass
            finally:
                for w in (writer, up_writer):
                    w.transport.abort()  # a dead link, not a clean close

        await asyncio.gather(pipe(reader, up_writer, True), pipe(up_reader, writer, False))


@pytest.fixture(scope="module", params=MODES)
def served(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[tuple[Stack, Served, dict[str, str]]]:
    with make_stack(request.param, tmp_path_factory.mktemp("stream") / "data") as stack:
        server = Served(stack, free_port())
        try:
            tokens = {role: stack.token(role) for role in ("mover", "operator", "admin")}
            yield stack, server, tokens
        finally:
            if server.process.poll() is None:
                server.stop()


def _tube(http: httpx.Client, admin: str) -> tuple[int, dict[str, int]]:
    tube = http.post("/api/v1/tubes", headers=auth(admin), json={"name": uuid.uuid4().hex[:8]})
    assert tube.status_code == 201, tube.text
    ids = {}
    for name, start, end in SEGMENTS:
        r = http.post(
            f"/api/v1/tubes/{tube.json()['id']}/segments",
            headers=auth(admin),
            json={"name": name, "chainage_start_m": start, "chainage_end_m": end},
        )
        assert r.status_code == 201, r.text
        ids[name] = r.json()["id"]
    return tube.json()["id"], ids


def _run_scans(http: httpx.Client, operator: str, run_id: str) -> dict[int, dict[str, Any]]:
    run = http.get(f"/api/v1/runs/{run_id}", headers=auth(operator))
    assert run.status_code == 200, run.text
    out = {}
    for seg in run.json()["segments"]:
        if seg.get("stored"):
            scan = http.get(f"/api/v1/scans/{seg['scan_id']}", headers=auth(operator)).json()
            out[seg["segment_id"]] = scan
    return out


def test_stream_cut_mid_run_resumes_losing_nothing_and_finds_the_moved_pillar(
    served: tuple[Stack, Served, dict[str, str]],
) -> None:
    stack, server, tokens = served
    mover, operator, admin = tokens["mover"], tokens["operator"], tokens["admin"]
    port = int(server.base.rsplit(":", 1)[1])
    with httpx.Client(base_url=server.base, timeout=60) as http:
        tube_a, seg_a = _tube(http, admin)
        tube_b, seg_b = _tube(http, admin)
        before = _scrape(http)

        async def runs() -> tuple[Any, Any, Any, Any, int]:
            common = dict(scene=SCENE, mover=MOVER, ack_timeout_s=10.0, backoff_initial_s=0.1)
            print(f"stream seeds: TW_STREAM_SEEDS={SEEDS[0]},{SEEDS[1]}")
            ref = await stream_simulated(server.base, mover, str(tube_a), seed=SEEDS[0], **common)
            proxy = CuttingProxy(port, cut_after_bytes=3_000_000)
            proxy_port = await proxy.start()
            cut = await stream_simulated(
                f"http://127.0.0.1:{proxy_port}", mover, str(tube_a), seed=SEEDS[1],
                changes=MOVED, **common,
            )  # fmt: skip
            assert proxy.server is not None
            proxy.server.close()
            # The same run without a cut, into a tube of its own (as references there).
            whole = await stream_simulated(
                server.base, mover, str(tube_b), seed=SEEDS[1], changes=MOVED, **common
            )
            # Streaming a finished run again sends nothing and stores nothing.
            again = await stream_simulated(
                server.base, mover, str(tube_a), seed=SEEDS[1], changes=MOVED,
                run_id=cut.run_id, **common,
            )  # fmt: skip
            return ref, cut, whole, again, proxy.cuts

        ref, cut, whole, again, cuts = asyncio.run(runs())
        assert cuts == 1 and cut.reconnects >= 1, cut
        assert cut.last_acked_sequence == cut.last_sequence == whole.last_sequence
        assert again.frames_sent == 0

        ref_scans = _run_scans(http, operator, ref.run_id)
        cut_scans = _run_scans(http, operator, cut.run_id)
        whole_scans = _run_scans(http, operator, whole.run_id)
        assert sorted(ref_scans) == sorted(cut_scans) == sorted(seg_a.values())
        assert all(s["kind"] == "reference" for s in ref_scans.values())
        assert all(s["kind"] == "comparison" for s in cut_scans.values())
        # Each stored scan carries the geometry its run header stated (the simulator's mount).
        mount_yz = SensorParams().mount.as_matrix()[1:3, 3]
        for scan in [*ref_scans.values(), *cut_scans.values()]:
            assert scan["geometry"]["source"] == "given", scan["geometry"]
            assert scan["geometry"]["axis_yz_m"] == pytest.approx(mount_yz, abs=1e-9)
        # Nothing lost, nothing doubled: the cut run's segment files are those of the whole run.
        for name in ("S1", "S2"):
            a, b = cut_scans[seg_a[name]], whole_scans[seg_b[name]]
            assert a["sha256"] == b["sha256"] and a["point_count"] == b["point_count"] > 50_000
        assert stack.count(Scan) == 6
        # The API process counted the six new scans, and none for the run streamed again.
        stored = ("tubewatch_stream_segments_total", (("outcome", "stored"),))
        assert _scrape(http).get(stored, 0) - before.get(stored, 0) == 6

        status = http.get(f"/api/v1/runs/{cut.run_id}", headers=auth(operator)).json()
        assert status["ended"] and status["segments_done"] == 2, status
        assert status["mover_chainage_m"] > SEGMENTS[-1][2]
        jobs = {}
        for seg in status["segments"]:
            jobs[seg["segment_id"]] = wait_for_comparison(
                http, operator, seg["comparison_id"], timeout_s=300
            )
        assert all(j["status"] == "done" for j in jobs.values()), jobs
        for sid, job in jobs.items():  # the core was given each scan's own geometry
            assert job["geometry"]["stored"]["reference"] == ref_scans[sid]["geometry"]
            assert job["geometry"]["stored"]["comparison"] == cut_scans[sid]["geometry"]
            assert job["geometry"]["used"] == job["geometry"]["stored"]
        anomalies = {
            sid: http.get(
                f"/api/v1/comparisons/{job['id']}/anomalies", headers=auth(operator)
            ).json()["data"]
            for sid, job in jobs.items()
        }
        near = [a for a in anomalies[seg_a["S2"]] if abs(a["chainage_m"] - PILLAR_X_M) < 0.4]
        assert near, anomalies[seg_a["S2"]]
        assert not [a for a in anomalies[seg_a["S1"]] if abs(a["chainage_m"] - PILLAR_X_M) < 1]
        listing = http.get("/api/v1/runs", headers=auth(operator)).json()
        mine = next(r for r in listing["data"] if r["run_id"] == cut.run_id)
        assert mine["comparisons_done"] == 2 and mine["comparisons_queued"] == 0


async def _exchange(url: str, token: str | None, frames: list[bytes]) -> tuple[list[Any], int]:
    """Send frames on one connection; the server's frames and its close code."""
    from websockets.asyncio.client import connect
    from websockets.exceptions import ConnectionClosed

    headers = {"Authorization": f"Bearer {token}"} if token else {}
    got: list[Any] = []
    async with connect(url, additional_headers=headers) as ws:
        try:
            for frame in frames:
                await ws.send(frame)
                await asyncio.sleep(0.05)
        except ConnectionClosed:
            # The server may refuse (and close) before all frames are out; what it said before
            # closing is still in the receive queue, read below.
            pass
        try:
            while True:
                # Generous for the first answer (a loaded machine may take seconds), short once
                # the server has spoken and only a close or silence can follow.
                wait = 2.0 if got else 30.0
                got.append(decode_frame(await asyncio.wait_for(ws.recv(), wait)))
        except ConnectionClosed:
            pass
        except TimeoutError:
            pass
        return got, ws.close_code or 0


def _header(tube_id: int, run_id: str) -> RunHeader:
    return RunHeader(run_id=run_id, tube_id=str(tube_id), direction=1, start_chainage_m=0.0)


def test_bad_frames_get_an_error_naming_the_problem_and_keep_what_was_stored(
    served: tuple[Stack, Served, dict[str, str]],
) -> None:
    _, server, tokens = served
    url = server.base.replace("http", "ws") + "/api/v1/stream/mover"
    with httpx.Client(base_url=server.base, timeout=60) as http:
        tube_id, _ = _tube(http, tokens["admin"])

    def error_of(token: str | None, frames: list[bytes]) -> tuple[ErrorFrame, int, list[Any]]:
        got, close = asyncio.run(_exchange(url, token, frames))
        errors = [f for f in got if isinstance(f, ErrorFrame)]
        assert len(errors) == 1, got
        return errors[0], close, got

    header = encode_run_header(_header(tube_id, "bad-" + uuid.uuid4().hex[:8]))
    err, close, _ = error_of(tokens["operator"], [header])
    assert err.code == ErrorCode.WRONG_ROLE and "operator" in err.message and close == 4013
    err, close, _ = error_of(None, [header])
    assert err.code == ErrorCode.UNAUTHORIZED and close == 4014

    cases = {
        ErrorCode.TRUNCATED: encode_odometry(1, 1.0, 0.0)[:25],
        ErrorCode.UNKNOWN_VERSION: HEADER.pack(MAGIC, 9, 3, 0, 1, 0),
        ErrorCode.TOO_LARGE: HEADER.pack(MAGIC, 1, 2, 0, 1, 2**31) + b"\0" * 8,
    }
    for code, frame in cases.items():
        run_header = encode_run_header(_header(tube_id, "bad-" + uuid.uuid4().hex[:8]))
        err, close, got = error_of(tokens["mover"], [run_header, frame])
        assert err.code == code and close == 4000 + int(code), (code, err)
        assert isinstance(got[0], ResumeFrame) and got[0].last_stored_sequence == 0

    # Time going backwards: the frame before it is stored, and stays stored.
    run_header = encode_run_header(_header(tube_id, "bad-" + uuid.uuid4().hex[:8]))
    odo = [encode_odometry(1, 1.0, 0.0), encode_odometry(2, 0.5, 0.1)]
    err, _, _ = error_of(tokens["mover"], [run_header, *odo])
    assert err.code == ErrorCode.TIME_BACKWARDS and "#2" in err.message
    got, _ = asyncio.run(_exchange(url, tokens["mover"], [run_header]))
    assert isinstance(got[0], ResumeFrame) and got[0].last_stored_sequence == 1, got
    # The same run id with another header is refused.
    other = _header(tube_id, RunHeader.model_validate_json(run_header[20:]).run_id)
    other = other.model_copy(update={"start_chainage_m": 3.0})
    err, _, _ = error_of(tokens["mover"], [encode_run_header(other)])
    assert err.code == ErrorCode.RUN_MISMATCH
    # A tube that does not exist.
    err, _, _ = error_of(tokens["mover"], [encode_run_header(_header(999_999, "bad-x1"))])
    assert err.code == ErrorCode.BAD_HEADER and "999999" in err.message


def _scrape(http: httpx.Client) -> dict[tuple[str, tuple[tuple[str, str], ...]], float]:
    r = http.get("/metrics")
    assert r.status_code == 200, r.text
    return {
        (s.name, tuple(sorted(s.labels.items()))): s.value
        for family in text_string_to_metric_families(r.text)
        for s in family.samples
    }


def test_metrics_count_what_a_stream_brought_its_resume_and_a_refusal(
    served: tuple[Stack, Served, dict[str, str]],
) -> None:
    _, server, tokens = served
    url = server.base.replace("http", "ws") + "/api/v1/stream/mover"
    beams = 300
    line = ScanLine(
        timestamp_s=0.02, angle_min_rad=-1.5, angle_increment_rad=0.01,
        ranges_m=np.full(beams, 2.0, np.float32),
    )  # fmt: skip
    data = [
        encode_odometry(1, 0.0, 0.0),
        encode_scan_line(2, line),
        encode_odometry(3, 0.05, 0.05),
    ]
    with httpx.Client(base_url=server.base, timeout=60) as http:
        tube_id, _ = _tube(http, tokens["admin"])
        header = encode_run_header(_header(tube_id, "metrics-" + uuid.uuid4().hex[:8]))
        before = _scrape(http)

        async def stream() -> tuple[float, list[Any]]:
            from websockets.asyncio.client import connect

            bearer = {"Authorization": f"Bearer {tokens['mover']}"}
            async with connect(url, additional_headers=bearer) as ws:
                await ws.send(header)
                assert isinstance(decode_frame(await ws.recv()), ResumeFrame)
                for frame in data:
                    await ws.send(frame)
                acked = decode_frame(await asyncio.wait_for(ws.recv(), 30))  # after 0.5 s
                active = (await asyncio.to_thread(_scrape, http))[
                    ("tubewatch_stream_active_runs", ())
                ]
                assert isinstance(acked, AckFrame) and acked.last_stored_sequence == 3
            got, _ = await _exchange(url, tokens["mover"], [header])  # a resume
            return active, got

        active, got = asyncio.run(stream())
        assert isinstance(got[0], ResumeFrame) and got[0].last_stored_sequence == 3, got
        refused, _ = asyncio.run(_exchange(url, tokens["operator"], [header]))
        assert isinstance(refused[0], ErrorFrame) and refused[0].code == ErrorCode.WRONG_ROLE
        deadline = time.monotonic() + 10
        while (after := _scrape(http))[("tubewatch_stream_active_runs", ())]:
            assert time.monotonic() < deadline, after  # the server lets the run go
            time.sleep(0.1)

    def grown(name: str, **labels: str) -> float:
        key = (name, tuple(sorted(labels.items())))
        return after.get(key, 0.0) - before.get(key, 0.0)

    assert active == 1  # this run, while its connection was open
    assert grown("tubewatch_stream_frames_total", kind="odometry") == 2
    assert grown("tubewatch_stream_frames_total", kind="scan_line") == 1
    assert grown("tubewatch_stream_points_total") == beams
    assert grown("tubewatch_stream_bytes_total") == sum(len(f) for f in data)
    assert grown("tubewatch_stream_resumes_total") == 1
    assert grown("tubewatch_stream_refusals_total", code="WRONG_ROLE") == 1


def test_a_rosbag_uploaded_over_rest_replays_to_the_cloud_of_the_direct_stream(
    served: tuple[Stack, Served, dict[str, str]], tmp_path: Path
) -> None:
    from tubewatch.io.rosbag import BagLayout, write_rosbag_ros1
    from tubewatch.simulate import simulate_run

    _, server, tokens = served
    mover, operator, admin = tokens["mover"], tokens["operator"], tokens["admin"]
    mover_params = MOVER.model_copy(update={"start_time_s": 100.0})  # ROS stamps are >= 0
    # A mount of its own (not the simulator's), so the stored geometry can only come from the TF.
    mount = MountParams(translation_m=(0.0, 0.25, 1.1), rpy_deg=(180.0, 0.0, 0.0))
    sensor = SensorParams(mount=mount)
    run = simulate_run(SCENE, sensor, mover_params, 5)
    bag = write_rosbag_ros1(
        tmp_path / "run.bag",
        run.lines,
        run.odometry,
        BagLayout(T_body_sensor=run.sensor.mount.as_matrix()),
    )
    with httpx.Client(base_url=server.base, timeout=120) as http:
        tube_direct, seg_direct = _tube(http, admin)
        tube_bag, seg_bag = _tube(http, admin)
        direct = asyncio.run(
            stream_simulated(
                server.base,
                mover,
                str(tube_direct),
                scene=SCENE,
                sensor=sensor,
                mover=mover_params,
                seed=5,
            )  # fmt: skip
        )
        refused = http.post(
            f"/api/v1/tubes/{tube_bag}/runs",
            headers=auth(operator),
            files={"file": ("run.bag", bag.read_bytes())},
        )
        assert refused.status_code == 403
        posted = http.post(
            f"/api/v1/tubes/{tube_bag}/runs",
            headers=auth(mover),
            files={"file": ("run.bag", bag.read_bytes())},
        )
        assert posted.status_code == 202, posted.text
        run_id = posted.json()["run_id"]
        deadline = time.monotonic() + 120
        while True:
            r = http.get(f"/api/v1/runs/{run_id}", headers=auth(operator))
            if r.status_code == 200 and (r.json()["ended"] or r.json()["error"]):
                break
            assert time.monotonic() < deadline, r.text
            time.sleep(0.3)
        assert r.json()["error"] is None and r.json()["segments_done"] == 2, r.json()
        direct_scans = _run_scans(http, operator, direct.run_id)
        bag_scans = _run_scans(http, operator, run_id)
        for name in ("S1", "S2"):
            a = _download(http, operator, direct_scans[seg_direct[name]]["id"], tmp_path)
            b = _download(http, operator, bag_scans[seg_bag[name]]["id"], tmp_path)
            assert len(a) == len(b) > 50_000
            # The bag keeps times in nanoseconds and angles in float32: float32 rounding only.
            assert np.abs(a.points - b.points).max() < 1e-5
            # The bag's TF and the stream's header both give the mount: the same geometry.
            for scan in (direct_scans[seg_direct[name]], bag_scans[seg_bag[name]]):
                assert scan["geometry"]["source"] == "given", scan
                assert scan["geometry"]["axis_yz_m"] == pytest.approx([0.25, 1.1], abs=1e-9)
                assert scan["geometry"]["rotation_hz"] == pytest.approx(
                    sensor.rotation_hz, rel=1e-3
                )
        with pytest.raises(StreamError):
            asyncio.run(
                stream_simulated(
                    server.base, operator, str(tube_bag), scene=SCENE, mover=MOVER, seed=5
                )
            )


def _download(http: httpx.Client, token: str, scan_id: int, tmp: Path) -> Any:
    r = http.get(f"/api/v1/scans/{scan_id}/file", headers=auth(token))
    assert r.status_code == 200
    path = tmp / f"scan-{scan_id}.pcd"
    path.write_bytes(r.content)
    return read_point_cloud(path)


def test_a_server_killed_mid_run_resumes_from_its_journal(
    served: tuple[Stack, Served, dict[str, str]],
) -> None:
    """SIGKILL the API mid-run: on restart the journal is replayed and the run completes with
    the same segment files as an uninterrupted run."""
    import signal
    import threading

    stack, server, tokens = served
    mover, operator, admin = tokens["mover"], tokens["operator"], tokens["admin"]
    with httpx.Client(base_url=server.base, timeout=60) as http:
        tube_kill, seg_kill = _tube(http, admin)
        tube_whole, seg_whole = _tube(http, admin)
    common = dict(scene=SCENE, mover=MOVER, seed=2, ack_timeout_s=10.0, backoff_initial_s=0.2)
    run_id = "kill-" + uuid.uuid4().hex[:8]
    outcome: dict[str, Any] = {}

    def stream() -> None:
        try:
            outcome["result"] = asyncio.run(
                stream_simulated(
                    server.base, mover, str(tube_kill), run_id=run_id, speed_factor=3.0,
                    max_reconnects=20, **common,
                )
            )  # fmt: skip
        except Exception as err:  # reported below
            outcome["error"] = err

    thread = threading.Thread(target=stream)
    thread.start()
    deadline = time.monotonic() + 60
    while True:
        state = stack.data_dir / "runs" / run_id / "state.json"
        if state.exists() and json.loads(state.read_text()).get("last_stored_sequence", 0) > 800:
            break
        assert time.monotonic() < deadline and thread.is_alive(), outcome
        time.sleep(0.05)
    server.process.send_signal(signal.SIGKILL)
    server.process.wait(30)
    port = int(server.base.rsplit(":", 1)[1])
    restarted = Served(stack, port)
    server.process = restarted.process  # the module fixture stops this one
    thread.join(120)
    assert "result" in outcome, outcome
    result = outcome["result"]
    assert result.reconnects >= 1 and result.last_acked_sequence == result.last_sequence
    whole = asyncio.run(stream_simulated(server.base, mover, str(tube_whole), **common))
    with httpx.Client(base_url=server.base, timeout=60) as http:
        killed = _run_scans(http, operator, run_id)
        uncut = _run_scans(http, operator, whole.run_id)
    for name in ("S1", "S2"):
        assert killed[seg_kill[name]]["sha256"] == uncut[seg_whole[name]]["sha256"]
    assert stack.count(Scan, Scan.mover_run_id == run_id) == 2


def test_a_run_says_which_segments_it_left_partial_and_why_and_exports_as_mcap(
    served: tuple[Stack, Served, dict[str, str]],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """The simulator's default run covers a segment as long as its scene; a segment longer
    than the run is left partial, and the run, the mover client and the listing say why."""
    from mcap.reader import make_reader

    from apps.mover import main_mover
    from tubewatch.io.rosbag import read_rosbag

    stack, server, tokens = served
    mover, operator, admin = tokens["mover"], tokens["operator"], tokens["admin"]
    with httpx.Client(base_url=server.base, timeout=60) as http:
        tubes = {}
        for name, end in (("fits", 3.0), ("longer", 5.0)):
            tube = http.post("/api/v1/tubes", headers=auth(admin), json={"name": uuid.uuid4().hex})
            http.post(
                f"/api/v1/tubes/{tube.json()['id']}/segments",
                headers=auth(admin),
                json={"name": f"S-{name}", "chainage_start_m": 0.0, "chainage_end_m": end},
            ).raise_for_status()
            tubes[name] = str(tube.json()["id"])
        argv = ["--server", server.base, "--token", mover, "--simulate", "--length", "3"]
        argv += ["--mover-speed", "1.5", "--json"]
        assert main_mover([*argv, "--tube", tubes["fits"]]) == 0
        stored = json.loads(capsys.readouterr().out)
        assert stored["server"]["segments_done"] == 1 and stored["server"]["warning"] is None

        assert main_mover([*argv, "--tube", tubes["longer"]]) == 4  # stored nothing
        said = capsys.readouterr()
        report = json.loads(said.out)["server"]
        assert report["segments_done"] == 0 and report["segments_partial"] == 1
        (partial,) = report["partial_segments"]
        assert partial["name"] == "S-longer"
        assert re.search(r"the run ended at 3\.[78]\d\d m before 5\.500 m", partial["reason"])
        assert report["warning"].startswith("stored nothing: every segment was left partial")
        assert "left partial, not stored: the run ended at 3." in said.err  # human lines too
        listing = http.get("/api/v1/runs", headers=auth(operator)).json()["data"]
        listed = next(r for r in listing if r["run_id"] == report["run_id"])
        assert listed["warning"] == report["warning"]

        # A mover reads its own runs, not another mover's.
        other = stack.token("mover", "another mover")
        own = http.get(f"/api/v1/runs/{report['run_id']}", headers=auth(mover))
        assert own.status_code == 200
        theirs = http.get(f"/api/v1/runs/{report['run_id']}", headers=auth(other))
        assert theirs.status_code == 403

        # The run as MCAP: ROS 2 LaserScan and Odometry, as Foxglove reads them.
        r = http.get(f"/api/v1/runs/{stored['run_id']}/export.mcap", headers=auth(operator))
        assert r.status_code == 200, r.text
        path = tmp_path / "run.mcap"
        path.write_bytes(r.content)
        with path.open("rb") as f:
            summary = make_reader(f).get_summary()
        assert summary is not None
        schemas = {s.name: s.encoding for s in summary.schemas.values()}
        assert schemas["sensor_msgs/msg/LaserScan"] == "ros2msg"
        assert schemas["nav_msgs/msg/Odometry"] == "ros2msg"
        channels = {c.topic: c.message_encoding for c in summary.channels.values()}
        assert channels["/scan"] == "cdr" and channels["/odom"] == "cdr"
        run = read_rosbag(path)
        state = http.get(f"/api/v1/runs/{stored['run_id']}", headers=auth(operator)).json()
        assert len(run.lines) == state["scan_lines"]
        assert run.odometry.chainage_m[0] < -0.5 and run.odometry.chainage_m[-1] > 3.5
        missing = http.get("/api/v1/runs/no-such-run/export.mcap", headers=auth(operator))
        assert missing.status_code == 404
