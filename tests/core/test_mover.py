"""The mover client against a real WebSocket server: a test double of the ack/resume protocol.

The double stores frames in batches (an ACK per batch), forgets an unacknowledged batch when
its connection drops, and can be told to drop a connection mid-run, answer with an ERROR, or
forget what it acknowledged. Every test checks what the server stored, frame by frame.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from dataclasses import dataclass, field
from http import HTTPStatus
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from apps.mover import (
    MoverOptions,
    StreamError,
    main_mover,
    stream_rosbag,
    stream_run,
    stream_url,
)
from tubewatch.io.rosbag import BagLayout, write_rosbag_ros2
from tubewatch.scan.assemble import assemble
from tubewatch.scan.protocol import (
    EndOfRunFrame,
    ErrorCode,
    OdometryFrame,
    ProtocolError,
    RunHeader,
    RunHeaderFrame,
    ScanLineFrame,
    StreamState,
    StreamValidator,
    decode_frame,
    encode_ack,
    encode_error,
    encode_resume,
)
from tubewatch.scan.types import Odometry, ScanLine

TOKEN = "mover-secret"


@dataclass
class StoredRun:
    header: RunHeader
    frames: list[Any] = field(default_factory=list)  # stored, in order
    state: StreamState = field(default_factory=StreamState)  # validator state when stored

    @property
    def last_stored(self) -> int:
        return self.frames[-1].sequence if self.frames else 0


@dataclass
class FakeServer:
    """Stores every ``ack_every`` frames; the behaviour switches are one-shot where noted."""

    ack_every: int = 8
    drop_after: set[int] = field(default_factory=set)  # drop on receiving these (once each)
    error_on_header: ErrorCode | None = None
    retryable_error_once: bool = False
    forget_after_drop: bool = False  # lose acknowledged frames after the first drop
    runs: dict[str, StoredRun] = field(default_factory=dict)
    connections: int = 0
    duplicates: int = 0
    max_unacked_bytes: int = 0
    errors_sent: list[str] = field(default_factory=list)
    url: str = ""

    async def handler(self, ws: Any) -> None:
        self.connections += 1
        try:
            first = decode_frame(await ws.recv())
            if not isinstance(first, RunHeaderFrame):
                await ws.send(encode_error(ErrorCode.OUT_OF_ORDER, "RUN_HEADER first"))
                return
            if self.error_on_header is not None:
                await ws.send(encode_error(self.error_on_header, "refused by the test"))
                return
            if self.retryable_error_once:
                self.retryable_error_once = False
                await ws.send(encode_error(ErrorCode.SERVER_ERROR, "busy", retryable=True))
                return
            run = self.runs.setdefault(first.header.run_id, StoredRun(first.header))
            if run.header != first.header:
                await ws.send(encode_error(ErrorCode.RUN_MISMATCH, "header differs"))
                return
            validator = StreamValidator(run.state)
            validator.check(first)
            await ws.send(encode_resume(run.last_stored))
            pending: list[Any] = []
            pending_bytes = 0
            async for message in ws:
                try:
                    frame = decode_frame(message)
                    new = validator.check(frame)
                except ProtocolError as err:
                    self.errors_sent.append(str(err))
                    await ws.send(encode_error(err.code, err.message))
                    return
                if not new:
                    self.duplicates += 1
                    continue
                if frame.sequence in self.drop_after:
                    # The link dies: this frame and the unacknowledged batch are lost.
                    self.drop_after.discard(frame.sequence)
                    if self.forget_after_drop:
                        run.frames.clear()
                        run.state = StreamState()
                    ws.transport.abort()
                    return
                pending.append(frame)
                pending_bytes += len(message)
                self.max_unacked_bytes = max(self.max_unacked_bytes, pending_bytes)
                if len(pending) >= self.ack_every or isinstance(frame, EndOfRunFrame):
                    run.frames += pending
                    run.state = validator.state
                    pending, pending_bytes = [], 0
                    await ws.send(encode_ack(run.last_stored))
        except Exception:  # noqa: BLE001 - a dropped client is the test's business, not ours
            return

    def check_token(self, connection: Any, request: Any) -> Any:
        if request.headers.get("Authorization") != f"Bearer {TOKEN}":
            return connection.respond(HTTPStatus.UNAUTHORIZED, "bad token\n")
        return None


@asynccontextmanager
async def running(server: FakeServer) -> AsyncIterator[FakeServer]:
    from websockets.asyncio.server import serve

    async with serve(
        server.handler, "127.0.0.1", 0, process_request=server.check_token
    ) as ws_server:
        port = next(iter(ws_server.sockets)).getsockname()[1]
        server.url = f"ws://127.0.0.1:{port}/stream"
        yield server


def small_run(n_lines: int = 60, beams: int = 500, odometry_hz: float = 100.0) -> tuple:
    """Lines at 20 Hz and odometry at 100 Hz of a mover at 0.5 m/s, built with numpy."""
    rng = np.random.default_rng(4)
    t_lines = 1000.0 + np.arange(n_lines) / 20.0
    lines = [
        ScanLine(
            float(t),
            -math.pi / 2,
            math.pi / beams,
            rng.uniform(1.0, 2.0, beams).astype(np.float32),
            rng.uniform(0, 1, beams).astype(np.float32),
            1.0 / 10_000,
        )
        for t in t_lines
    ]
    t_odo = np.arange(t_lines[0], t_lines[-1] + 0.1, 1.0 / odometry_hz)
    angle = 0.01 * np.sin(t_odo)
    attitude = np.column_stack([np.cos(angle), np.sin(angle), np.zeros_like(angle), 0 * angle])
    odometry = Odometry(t_odo, 50.0 + 0.5 * (t_odo - t_odo[0]), attitude)
    return lines, odometry


def run_header(run_id: str = "run-test-1", tube_id: str = "tube-A") -> RunHeader:
    return RunHeader(run_id=run_id, tube_id=tube_id, direction=1, start_chainage_m=50.0)


def expected_frames(lines: list[ScanLine], odometry: Odometry) -> list[tuple[str, float]]:
    """What must arrive, in order: (kind, timestamp), odometry first at equal times."""
    events = [("odometry", float(t)) for t in odometry.timestamps_s]
    events += [("scan", line.timestamp_s) for line in lines]
    return sorted(events, key=lambda e: (e[1], e[0] != "odometry"))


def assert_stored_exactly_once_in_order(
    stored: StoredRun, lines: list[ScanLine], odometry: Odometry
) -> None:
    expected = expected_frames(lines, odometry)
    assert [f.sequence for f in stored.frames] == list(range(1, len(expected) + 2))
    assert isinstance(stored.frames[-1], EndOfRunFrame)
    by_time = {line.timestamp_s: line for line in lines}
    odo_index = {float(t): i for i, t in enumerate(odometry.timestamps_s)}
    for frame, (kind, t) in zip(stored.frames[:-1], expected, strict=True):
        if kind == "scan":
            assert isinstance(frame, ScanLineFrame) and frame.line.timestamp_s == t
            np.testing.assert_array_equal(frame.line.ranges_m, by_time[t].ranges_m)
            np.testing.assert_array_equal(frame.line.intensities, by_time[t].intensities)
        else:
            assert isinstance(frame, OdometryFrame) and frame.timestamp_s == t
            i = odo_index[t]
            assert frame.chainage_m == odometry.chainage_m[i]
            assert odometry.attitude_wxyz is not None
            np.testing.assert_array_equal(frame.attitude_wxyz, odometry.attitude_wxyz[i])


def stream(server: FakeServer, lines: list, odometry: Odometry, **options: Any) -> Any:
    options.setdefault("backoff_initial_s", 0.01)
    options.setdefault("ack_timeout_s", 5.0)
    header = options.pop("header", run_header())
    return stream_run(server.url, TOKEN, header.tube_id, lines, odometry, header, **options)


def run_async(coro_factory: Callable[[], Any]) -> Any:
    return asyncio.run(asyncio.wait_for(coro_factory(), 30))


# --- delivery --------------------------------------------------------------------------------


def test_a_dropped_connection_resumes_and_every_frame_arrives_exactly_once_in_order() -> None:
    lines, odometry = small_run()
    progress: list[float] = []

    async def scenario() -> tuple[Any, FakeServer]:
        # Drop on frame 150: frames 145-149 were received but not yet acknowledged (lost).
        async with running(FakeServer(ack_every=8, drop_after={150})) as server:
            result = await stream(
                server, lines, odometry, on_progress=lambda f, stage: progress.append(f)
            )
            return result, server

    result, server = run_async(scenario)
    stored = server.runs["run-test-1"]
    assert_stored_exactly_once_in_order(stored, lines, odometry)
    assert server.connections == 2 and result.reconnects == 1
    n = len(lines) + len(odometry.timestamps_s) + 1
    assert result.last_sequence == result.last_acked_sequence == n
    # The resend began right after the last ACK (144): 145..150 and whatever was in flight.
    assert result.frames_resent >= 6
    assert result.frames_sent == n + result.frames_resent
    assert server.duplicates == 0  # the client resumed exactly where the server said
    assert progress[-1] == 1.0 and progress == sorted(progress)


def test_several_drops_and_a_retryable_error_still_deliver_everything() -> None:
    lines, odometry = small_run()

    async def scenario() -> tuple[Any, FakeServer]:
        fake = FakeServer(ack_every=5, drop_after={3, 40, 41, 200}, retryable_error_once=True)
        async with running(fake) as server:
            return await stream(server, lines, odometry), server

    result, server = run_async(scenario)
    assert_stored_exactly_once_in_order(server.runs["run-test-1"], lines, odometry)
    assert result.reconnects == 5  # the retryable error, then four drops (41 after 40's)


def test_the_unacknowledged_buffer_stays_within_its_bound() -> None:
    lines, odometry = small_run(n_lines=40, beams=2000)
    frame_bytes = 20 + 36 + 8 * 2000  # one scan-line frame with intensities
    bound = 6 * frame_bytes

    async def scenario() -> tuple[Any, FakeServer]:
        async with running(FakeServer(ack_every=3)) as server:
            return await stream(server, lines, odometry, max_buffered_bytes=bound), server

    result, server = run_async(scenario)
    assert_stored_exactly_once_in_order(server.runs["run-test-1"], lines, odometry)
    # The client stops sending once `bound` bytes wait for an ACK (plus the frame that
    # crossed it); without the bound all 40 lines would be in flight at once.
    assert server.max_unacked_bytes <= bound + frame_bytes
    assert result.reconnects == 0


def test_a_run_already_stored_is_not_sent_again() -> None:
    lines, odometry = small_run(n_lines=10)

    async def scenario() -> tuple[Any, Any, FakeServer]:
        async with running(FakeServer()) as server:
            first = await stream(server, lines, odometry)
            again = await stream(server, lines, odometry)
            return first, again, server

    first, again, server = run_async(scenario)
    assert again.frames_sent == 0 and again.last_acked_sequence == first.last_sequence
    assert_stored_exactly_once_in_order(server.runs["run-test-1"], lines, odometry)


def test_speed_factor_paces_the_stream() -> None:
    lines, odometry = small_run(n_lines=21)  # 1.0 s of lines, odometry to 1.1 s

    async def scenario(speed: float | None) -> float:
        async with running(FakeServer(ack_every=4)) as server:
            start = time.monotonic()
            await stream(
                server, lines, odometry, speed_factor=speed, header=run_header(f"pace-{speed}")
            )
            return time.monotonic() - start

    paced = run_async(lambda: scenario(4.0))
    assert 1.1 / 4.0 - 0.01 <= paced < 1.1 / 4.0 + 1.0
    fast = run_async(lambda: scenario(None))
    assert fast < paced


# --- refusals --------------------------------------------------------------------------------


def test_a_wrong_token_fails_at_once_without_retrying() -> None:
    lines, odometry = small_run(n_lines=5)

    async def scenario() -> FakeServer:
        async with running(FakeServer()) as server:
            with pytest.raises(StreamError) as info:
                header = run_header()
                await stream_run(server.url, "wrong", "tube-A", lines, odometry, header)
            assert info.value.code == ErrorCode.UNAUTHORIZED and "401" in str(info.value)
            return server

    server = run_async(scenario)
    assert server.connections == 0 and server.runs == {}


def test_an_error_frame_from_the_server_stops_the_run_with_its_code() -> None:
    lines, odometry = small_run(n_lines=5)

    async def scenario() -> None:
        async with running(FakeServer(error_on_header=ErrorCode.RUN_MISMATCH)) as server:
            with pytest.raises(StreamError) as info:
                await stream(server, lines, odometry)
            assert info.value.code == ErrorCode.RUN_MISMATCH
            assert "refused by the test" in str(info.value)
            assert server.connections == 1  # not retried

    run_async(scenario)


def test_a_server_that_loses_acknowledged_frames_is_detected() -> None:
    lines, odometry = small_run(n_lines=30)

    async def scenario() -> None:
        async with running(FakeServer(drop_after={60}, forget_after_drop=True)) as server:
            with pytest.raises(StreamError, match="frames it stored are lost"):
                await stream(server, lines, odometry)

    run_async(scenario)


def test_no_server_gives_up_after_max_reconnects() -> None:
    lines, odometry = small_run(n_lines=5)

    async def scenario() -> None:
        start = time.monotonic()
        with pytest.raises(StreamError, match="after 3 failed connections") as info:
            header = run_header()
            await stream_run(
                "ws://127.0.0.1:9/stream",  # the discard port: nothing listens
                TOKEN,
                "tube-A",
                lines,
                odometry,
                header,
                max_reconnects=2,
                backoff_initial_s=0.01,
            )
        assert "stored up to 0" in str(info.value)
        assert time.monotonic() - start < 5

    run_async(scenario)


def test_bad_input_is_refused_before_connecting() -> None:
    lines, odometry = small_run(n_lines=5)
    bad_odometry = Odometry(odometry.timestamps_s[::-1].copy(), odometry.chainage_m)
    cases: list[tuple[dict[str, Any], str]] = [
        ({"odometry": bad_odometry}, "odometry time does not increase"),
        ({"lines": lines[::-1]}, "scan line time goes backwards"),
        ({"lines": []}, "needs scan lines and odometry, got 0 lines"),
        (
            {"lines": [*lines, ScanLine(2000.0, math.nan, 0.1, np.ones(3, np.float32))]},
            "scan line 5 cannot be sent: angle_min_rad is nan",
        ),
        (
            {
                "odometry": Odometry(
                    odometry.timestamps_s, odometry.chainage_m, 2 * odometry.attitude_wxyz
                )
            },
            "odometry attitude 0 is not a unit quaternion",
        ),
        ({"tube_id": "other"}, "differs from tube_id"),
        ({"speed_factor": 0.0}, "speed_factor"),
        ({"token": ""}, "token is empty"),
        ({"server_url": "ftp://x"}, "must be http"),
    ]
    for change, message in cases:
        args: dict[str, Any] = {
            "server_url": "ws://127.0.0.1:9/",
            "token": TOKEN,
            "tube_id": "tube-A",
            "lines": lines,
            "odometry": odometry,
            "header": run_header(),
        }
        args.update(change)
        with pytest.raises(ValueError, match=message):
            asyncio.run(stream_run(**args))


def test_stream_url_maps_server_urls() -> None:
    assert stream_url("http://h:8000") == "ws://h:8000/api/v1/stream/mover"
    assert stream_url("https://h/") == "wss://h/api/v1/stream/mover"
    assert stream_url("ws://h:1/custom?x=1") == "ws://h:1/custom?x=1"
    with pytest.raises(ValueError, match="with a host"):
        stream_url("http://")


# --- bags and the command --------------------------------------------------------------------


def test_a_rosbag_streams_to_the_server_and_assembles_like_the_bag(tmp_path: Path) -> None:
    lines, odometry = small_run(n_lines=30)
    T = np.eye(4)
    T[:3, 3] = (0.05, 0.0, 0.4)
    bag = write_rosbag_ros2(tmp_path / "bag", lines, odometry, BagLayout(T_body_sensor=T))

    async def scenario() -> tuple[Any, FakeServer]:
        async with running(FakeServer(drop_after={77})) as server:
            result = await stream_rosbag(
                server.url, TOKEN, "tube-A", bag, backoff_initial_s=0.01, ack_timeout_s=5.0
            )
            return result, server

    result, server = run_async(scenario)
    (stored,) = server.runs.values()
    assert stored.header.run_id == result.run_id and result.run_id.startswith("bag-")
    assert stored.header.source == "rosbag:bag"
    np.testing.assert_allclose(stored.header.mount_matrix(), T, atol=1e-9)
    assert stored.header.sensor.rotation_hz == pytest.approx(20.0)
    assert stored.header.sensor.pulse_rate_hz == pytest.approx(10_000.0, rel=1e-6)
    got_lines = [f.line for f in stored.frames if isinstance(f, ScanLineFrame)]
    odo_frames = [f for f in stored.frames if isinstance(f, OdometryFrame)]
    got_odometry = Odometry(
        np.array([f.timestamp_s for f in odo_frames]),
        np.array([f.chainage_m for f in odo_frames]),
        np.array([f.attitude_wxyz for f in odo_frames]),
    )
    params = stored.header.assemble_params()
    server_cloud = assemble(got_lines, got_odometry, params, chainage_origin_m=50.0)
    direct = assemble(lines, odometry, params, chainage_origin_m=50.0)
    assert len(server_cloud) == len(direct) > 10_000
    np.testing.assert_allclose(server_cloud.points, direct.points, atol=2e-5)


def test_main_mover_replays_a_bag_and_reports_bad_options(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    lines, odometry = small_run(n_lines=8)
    bag = write_rosbag_ros2(tmp_path / "bag", lines, odometry)

    async def scenario() -> tuple[int, FakeServer]:
        async with running(FakeServer()) as server:
            argv = ["--server", server.url, "--token", TOKEN, "--tube", "t1", "--rosbag", str(bag)]
            # main_mover runs its own event loop: give it a thread of its own.
            return await asyncio.to_thread(main_mover, argv), server

    code, server = run_async(scenario)
    assert code == 0 and len(server.runs) == 1
    said = capsys.readouterr()
    assert "delivered: 55 frames" in said.out or "delivered:" in said.out
    # This test double serves no API: the client says it cannot tell what was stored.
    assert "could not read what the server stored" in said.err
    assert main_mover({"server": "ws://x", "token": TOKEN, "tube": "t"}) == 2
    assert "exactly one of --simulate and --rosbag" in capsys.readouterr().err
    missing = MoverOptions(server="ws://127.0.0.1:9", token=TOKEN, tube="t", rosbag=tmp_path / "x")
    assert main_mover(missing) == 3  # bad input
    assert "does not exist" in capsys.readouterr().err


def test_a_simulated_run_streams_and_the_server_can_assemble_and_cut_it_on_arrival() -> None:
    from apps.mover import simulated_mover
    from tubewatch.scan.assemble import StreamAssembler
    from tubewatch.scan.segmenter import Segmenter
    from tubewatch.simulate import SceneParams, SensorParams, simulate_run

    argv = ["--token", TOKEN, "--tube", "tube-S", "--simulate", "--seed", "5"]
    argv += ["--length-m", "1.5", "--chainage-m", "300", "--mover-speed-mps", "1.7"]

    async def scenario() -> tuple[int, FakeServer]:
        async with running(FakeServer(drop_after={90})) as server:
            code = await asyncio.to_thread(main_mover, ["--server", server.url, *argv])
            return code, server

    code, server = run_async(scenario)
    assert code == 0
    (stored,) = server.runs.values()
    header = stored.header
    sim = simulate_run(
        SceneParams(length_m=1.5, chainage_m=300.0),
        SensorParams(),
        simulated_mover(1.5, 1.7),
        seed=5,
    )
    # The run covers its scene and the margin either side (so a segment of it is not partial).
    assert sim.odometry.chainage_m[0] < 300.0 - 0.5 and sim.odometry.chainage_m[-1] > 301.5 + 0.5
    assert header.tube_id == "tube-S" and header.direction == 1
    np.testing.assert_array_equal(header.mount_matrix(), SensorParams().mount.as_matrix())
    assert len(stored.frames) == len(sim.lines) + len(sim.odometry.timestamps_s) + 1

    # What the phase-2 server will do, frame by frame: assemble, cut, compare with offline.
    bounds = [(299.0 + 0.5 * k, 299.5 + 0.5 * k) for k in range(8)]
    assembler = StreamAssembler(header.assemble_params(), chainage_origin_m=300.0)
    segmenter = Segmenter(bounds, overlap_m=0.2, start_chainage_m=header.start_chainage_m)
    line_times: list[float] = []
    odo_t: list[float] = []
    odo_x: list[float] = []
    online = []
    for frame in stored.frames:
        if isinstance(frame, OdometryFrame):
            assembler.add_odometry(frame.timestamp_s, frame.chainage_m, frame.attitude_wxyz)
            odo_t.append(frame.timestamp_s)
            odo_x.append(frame.chainage_m)
        elif isinstance(frame, ScanLineFrame):
            assembler.add_scan_line(frame.line)
            line_times.append(frame.line.timestamp_s)
        else:
            online += segmenter.add(assembler.drain(final=True), odo_x[-1]) + segmenter.flush()
            break
        pending = assembler.pending_lines
        if line_times and odo_t:
            oldest = line_times[-pending] if pending else line_times[-1]
            chunk = assembler.drain()
            online += segmenter.add(chunk, float(np.interp(oldest, odo_t, odo_x)))
    offline_cloud = assemble(
        sim.lines, sim.odometry, header.assemble_params(), chainage_origin_m=300
    )
    offline = Segmenter(bounds, overlap_m=0.2, start_chainage_m=header.start_chainage_m)
    expected = offline.add(offline_cloud, odo_x[-1]) + offline.flush()
    assert [s.index for s in online] == [s.index for s in expected] and len(online) >= 3
    for got, want in zip(online, expected, strict=True):
        assert len(got.cloud) == len(want.cloud) > 0 and got.partial == want.partial
        key_g = np.lexsort((got.cloud.fields["timestamp_s"], got.cloud.fields["line"]))
        key_w = np.lexsort((want.cloud.fields["timestamp_s"], want.cloud.fields["line"]))
        np.testing.assert_allclose(got.cloud.points[key_g], want.cloud.points[key_w], atol=1e-6)
    assert segmenter.late_point_count == 0
