"""The mover's streaming client: scan lines and odometry to the server, losing nothing.

The mover's link is wireless (seed paper, Section 3.2), so connections drop. The client
numbers every frame, keeps the frames the server has not acknowledged in a bounded buffer,
and after a drop reconnects with backoff, sends the same run header again and continues
from the sequence number the server's RESUME names (docs/stream-protocol.md).

This is an edge of the project, not a stage: it imports ``websockets`` and the core's stages
never import it.
"""

from __future__ import annotations

import argparse
import asyncio
import importlib.util
import math
import os
import random
import sys
import time
import uuid
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal
from urllib.parse import urlsplit, urlunsplit

from pydantic import BaseModel, ConfigDict, Field, model_validator

from tubewatch.scan.protocol import (
    AckFrame,
    ErrorCode,
    ErrorFrame,
    Frame,
    ProtocolError,
    ResumeFrame,
    RunHeader,
    RunPlan,
    SensorModel,
    decode_frame,
    encode_run_header,
    header_for_rosbag,
)
from tubewatch.scan.protocol import encode_run as encode_run  # the frames this client sends
from tubewatch.scan.types import Odometry, ProgressFn, ScanLine, no_progress

if TYPE_CHECKING:  # imported where used: replaying a bag needs no simulator, and back
    from websockets.asyncio.client import ClientConnection

    from tubewatch.simulate import Change, MoverParams, SceneParams, SensorParams, SimulatedRun

DEFAULT_STREAM_PATH = "/api/v1/stream/mover"
"""Where the server's WebSocket route listens when --server names only the host."""
DEFAULT_MAX_BUFFERED_BYTES = 256 * 1024 * 1024
"""Unacknowledged frames held at most (about 7 minutes of 3750-beam lines at 20 Hz)."""
SIMULATED_RUN_MARGIN_M = 0.8
"""A simulated run starts this far before its scene and ends this far beyond it: the server
stores a segment only when the run covered it and the overlap beyond both ends (0.5 m), so a
run exactly as long as its segment would leave it partial and store nothing. The scene's walls
run 1 m beyond its ends (SceneParams.margin_m), so the scanner still sees a tube there."""


class StreamError(RuntimeError):
    """The run could not be delivered; ``code`` is the server's ERROR code if it sent one."""

    def __init__(self, message: str, code: ErrorCode | None = None) -> None:
        super().__init__(message if code is None else f"{code.name}: {message}")
        self.code = code


class _LinkDownError(Exception):
    """The link is unusable for now: reconnect and resume."""


@dataclass(frozen=True)
class StreamResult:
    """How a run went over the link.

    last_sequence: the END_OF_RUN frame's sequence number (data frames are 1..last - 1).
    frames_sent: every send, resends included; frames_resent counts only the resends.
    reconnects: connections opened after the first.
    """

    run_id: str
    last_sequence: int
    last_acked_sequence: int
    frames_sent: int
    frames_resent: int
    bytes_sent: int
    reconnects: int
    duration_s: float


def stream_url(server_url: str) -> str:
    """The WebSocket URL for a server URL: http(s) becomes ws(s); a bare host gets the route."""
    parts = urlsplit(server_url)
    scheme = {"http": "ws", "https": "wss", "ws": "ws", "wss": "wss"}.get(parts.scheme)
    if scheme is None or not parts.netloc:
        raise ValueError(f"server URL {server_url!r} must be http(s):// or ws(s):// with a host")
    path = parts.path if parts.path not in ("", "/") else DEFAULT_STREAM_PATH
    return urlunsplit((scheme, parts.netloc, path, parts.query, ""))


# --- the client --------------------------------------------------------------------------------


class _Client:
    """State that outlives a connection: the unacknowledged buffer and the counters."""

    def __init__(
        self,
        plan: RunPlan,
        header: RunHeader,
        *,
        speed_factor: float | None,
        on_progress: ProgressFn,
        max_buffered_bytes: int,
        ack_timeout_s: float,
    ) -> None:
        self.plan = plan
        self.header_bytes = encode_run_header(header)
        self.run_id = header.run_id
        self.speed_factor = speed_factor
        self.on_progress = on_progress
        self.max_buffered_bytes = max_buffered_bytes
        self.ack_timeout_s = ack_timeout_s
        self.buffer: deque[tuple[int, bytes]] = deque()  # (sequence, frame), oldest first
        self.buffered_bytes = 0
        self.acked = 0  # last sequence the server has stored
        self.produced = 0  # highest sequence ever encoded (and so sent at least once)
        self.frames_sent = 0
        self.frames_resent = 0
        self.bytes_sent = 0
        self.clock_start: float | None = None  # wall clock of the first new frame sent
        self.clock_t0 = 0.0  # and its timestamp
        self.acked_event = asyncio.Event()

    @property
    def done(self) -> bool:
        return self.acked >= self.plan.end_sequence

    def record_ack(self, last_stored: int, *, resume: bool) -> None:
        """Drop stored frames from the buffer; refuse acks that contradict what was sent."""
        if resume and self.produced < last_stored <= self.plan.end_sequence:
            # An earlier process streamed this run id that far (a restart): skip what is stored.
            self.produced = last_stored
        if last_stored > self.produced:
            what = "RESUME" if resume else "ACK"
            raise StreamError(
                f"server's {what} claims sequence {last_stored} stored, but run "
                f"{self.run_id} has only {self.plan.end_sequence} frames and {self.produced} "
                "were sent",
                ErrorCode.RUN_MISMATCH,
            )
        if last_stored < self.acked:
            if resume:
                raise StreamError(
                    f"server resumes run {self.run_id} after {last_stored}, but had acknowledged "
                    f"{self.acked}: frames it stored are lost and cannot be sent again"
                )
            return  # a stale ack changes nothing
        self.acked = last_stored
        while self.buffer and self.buffer[0][0] <= last_stored:
            self.buffered_bytes -= len(self.buffer.popleft()[1])
        self.acked_event.set()
        self.on_progress(min(1.0, self.acked / self.plan.end_sequence), "stream")

    async def session(self, ws: ClientConnection) -> None:
        """One connection: header, RESUME, then send and receive until the run is stored."""
        await ws.send(self.header_bytes)
        reply = await self._recv_frame(ws, "RESUME")
        if not isinstance(reply, ResumeFrame):
            raise StreamError(
                f"server answered the run header with {type(reply).__name__}, not RESUME"
            )
        self.record_ack(reply.last_stored_sequence, resume=True)
        if self.done:
            return
        sender = asyncio.create_task(self._send_all(ws, reply.last_stored_sequence + 1))
        receiver = asyncio.create_task(self._receive_acks(ws))
        try:
            done, _ = await asyncio.wait({sender, receiver}, return_when=asyncio.FIRST_EXCEPTION)
            for task in done:
                task.result()  # re-raises the first failure
            # Everything is sent; the run is complete once END_OF_RUN is acknowledged.
            await asyncio.wait_for(receiver, self.ack_timeout_s)
        except TimeoutError:
            raise _LinkDownError(f"no ACK within {self.ack_timeout_s} s") from None
        finally:
            for task in (sender, receiver):
                task.cancel()
            await asyncio.gather(sender, receiver, return_exceptions=True)

    async def _recv_frame(self, ws: ClientConnection, expecting: str) -> Frame:
        try:
            data = await asyncio.wait_for(ws.recv(), self.ack_timeout_s)
        except TimeoutError:
            raise _LinkDownError(f"no {expecting} within {self.ack_timeout_s} s") from None
        if isinstance(data, str):
            raise StreamError(f"server sent a text message where a binary frame belongs: {data!r}")
        try:
            frame = decode_frame(data)
        except ProtocolError as err:
            raise StreamError(f"server sent a bad frame: {err}") from None
        if isinstance(frame, ErrorFrame):
            if frame.retryable:
                raise _LinkDownError(f"server error {frame.code.name}: {frame.message}")
            raise StreamError(frame.message, frame.code)
        return frame

    async def _receive_acks(self, ws: ClientConnection) -> None:
        while not self.done:
            frame = await self._recv_frame(ws, "ACK")
            if not isinstance(frame, AckFrame):
                raise StreamError(f"server sent {type(frame).__name__} in the middle of a run")
            self.record_ack(frame.last_stored_sequence, resume=False)

    async def _send_all(self, ws: ClientConnection, first: int) -> None:
        sequence = first
        # Resend what the server lost, straight from the buffer.
        for buffered_sequence, frame in list(self.buffer):
            if buffered_sequence >= sequence:
                await self._send(ws, frame)
                self.frames_resent += 1
                sequence = buffered_sequence + 1
        while sequence <= self.plan.end_sequence:
            await self._wait_for_room()
            await self._pace(sequence)
            frame = self.plan.encode(sequence)
            self.buffer.append((sequence, frame))
            self.buffered_bytes += len(frame)
            self.produced = sequence
            await self._send(ws, frame)
            sequence += 1

    async def _send(self, ws: ClientConnection, frame: bytes) -> None:
        await ws.send(frame)
        self.frames_sent += 1
        self.bytes_sent += len(frame)

    async def _wait_for_room(self) -> None:
        while self.buffered_bytes >= self.max_buffered_bytes:
            self.acked_event.clear()
            try:
                await asyncio.wait_for(self.acked_event.wait(), self.ack_timeout_s)
            except TimeoutError:
                raise _LinkDownError(
                    f"buffer full ({self.buffered_bytes} bytes) and no ACK within "
                    f"{self.ack_timeout_s} s"
                ) from None

    async def _pace(self, sequence: int) -> None:
        """At speed_factor s, a frame is due (t - t0) / s after the first new frame (t0)."""
        if self.speed_factor is None:
            return
        now = time.monotonic()
        if self.clock_start is None:
            self.clock_start, self.clock_t0 = now, self.plan.time_of(sequence)
        due = self.clock_start + (self.plan.time_of(sequence) - self.clock_t0) / self.speed_factor
        if due > now:
            await asyncio.sleep(due - now)


async def stream_run(
    server_url: str,
    token: str,
    tube_id: str,
    lines: Sequence[ScanLine],
    odometry: Odometry,
    header: RunHeader,
    *,
    speed_factor: float | None = None,
    on_progress: ProgressFn = no_progress,
    max_reconnects: int = 10,
    max_buffered_bytes: int = DEFAULT_MAX_BUFFERED_BYTES,
    ack_timeout_s: float = 30.0,
    backoff_initial_s: float = 0.5,
    backoff_max_s: float = 15.0,
    open_timeout_s: float = 10.0,
) -> StreamResult:
    """Stream one run to the server and return once the server has stored all of it.

    lines: scan lines with non-decreasing timestamps; odometry: strictly increasing times.
        Both are interleaved in timestamp order and numbered 1, 2, ...; END_OF_RUN follows.
    header: the run header; its tube_id must equal ``tube_id``.
    speed_factor: None sends as fast as the link takes; 1.0 at the pace the data was
        measured, 10.0 ten times faster.
    max_reconnects: consecutive failed connections (without a new ACK) before giving up.
    max_buffered_bytes: unacknowledged frames held at most; sending pauses until an ACK
        makes room (and reconnects if none comes within ack_timeout_s).
    Raises StreamError when the server refuses the run or the link stays down, ValueError
    for bad input (before connecting).
    """
    from websockets.asyncio.client import connect
    from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidStatus

    if header.tube_id != tube_id:
        raise ValueError(f"header.tube_id {header.tube_id!r} differs from tube_id {tube_id!r}")
    if speed_factor is not None and not (math.isfinite(speed_factor) and speed_factor > 0):
        raise ValueError(f"speed_factor must be None or > 0, got {speed_factor}")
    if max_reconnects < 0:
        raise ValueError(f"max_reconnects must be >= 0, got {max_reconnects}")
    if max_buffered_bytes <= 0:
        raise ValueError(f"max_buffered_bytes must be > 0, got {max_buffered_bytes}")
    if not token:
        raise ValueError("token is empty: the server needs the mover's bearer token")
    url = stream_url(server_url)
    client = _Client(
        RunPlan(lines, odometry),
        header,
        speed_factor=speed_factor,
        on_progress=on_progress,
        max_buffered_bytes=max_buffered_bytes,
        ack_timeout_s=ack_timeout_s,
    )
    started = time.monotonic()
    connections = 0
    failures = 0
    last_problem = ""
    while True:
        acked_before = client.acked
        try:
            async with connect(
                url,
                additional_headers={"Authorization": f"Bearer {token}"},
                open_timeout=open_timeout_s,
            ) as ws:
                connections += 1
                await client.session(ws)
        except InvalidStatus as err:
            status = err.response.status_code
            if status in (401, 403):
                raise StreamError(
                    f"server refused the mover's token (HTTP {status})", ErrorCode.UNAUTHORIZED
                ) from None
            if status < 500 and status != 429:
                raise StreamError(f"server refused the stream at {url}: HTTP {status}") from None
            last_problem = f"HTTP {status}"
        except (_LinkDownError, ConnectionClosed, InvalidHandshake, OSError, TimeoutError) as err:
            last_problem = f"{type(err).__name__}: {err}"
        if client.done:
            return StreamResult(
                run_id=client.run_id,
                last_sequence=client.plan.end_sequence,
                last_acked_sequence=client.acked,
                frames_sent=client.frames_sent,
                frames_resent=client.frames_resent,
                bytes_sent=client.bytes_sent,
                reconnects=max(connections - 1, 0),
                duration_s=time.monotonic() - started,
            )
        failures = 0 if client.acked > acked_before else failures + 1
        if failures > max_reconnects:
            raise StreamError(
                f"gave up on run {client.run_id} after {failures} failed connections without "
                f"progress; stored up to {client.acked} of {client.plan.end_sequence}; "
                f"last problem: {last_problem}"
            )
        # Exponential backoff with jitter, so many movers do not reconnect in step.
        delay = min(backoff_max_s, backoff_initial_s * 2 ** max(failures - 1, 0))
        await asyncio.sleep(delay * random.uniform(0.5, 1.0))


# --- convenience: simulated runs and ROS bags --------------------------------------------------


async def stream_rosbag(
    server_url: str,
    token: str,
    tube_id: str,
    path: str | Path,
    *,
    scan_topic: str | None = None,
    odom_topic: str | None = None,
    run_id: str | None = None,
    **stream_options: Any,
) -> StreamResult:
    """Replay a ROS1 or ROS2 bag to the server (see :func:`stream_run` for the options)."""
    from tubewatch.io.rosbag import read_rosbag

    run = read_rosbag(path, scan_topic=scan_topic, odom_topic=odom_topic)
    header = header_for_rosbag(
        run, tube_id=tube_id, run_id=run_id, source=f"rosbag:{Path(path).name}"
    )
    return await stream_run(
        server_url, token, tube_id, run.lines, run.odometry, header, **stream_options
    )


def header_for_simulation(
    run: SimulatedRun, *, tube_id: str, run_id: str | None = None, source: str = "simulate"
) -> RunHeader:
    """A run header describing a :class:`tubewatch.simulate.SimulatedRun` (nominal mount)."""
    sensor = run.sensor
    chainage = run.odometry.chainage_m
    return RunHeader(
        run_id=run_id or _new_run_id(),
        tube_id=tube_id,
        direction=1 if chainage[-1] >= chainage[0] else -1,
        sensor=SensorModel(
            model="tubewatch-simulator",
            rotation_hz=sensor.rotation_hz,
            pulse_rate_hz=sensor.pulse_rate_hz,
            fov_rad=math.radians(sensor.fov_deg),
            min_range_m=sensor.min_range_m,
            max_range_m=sensor.max_range_m,
        ),
        T_body_sensor=tuple(tuple(float(v) for v in row) for row in sensor.mount.as_matrix()),
        start_chainage_m=float(chainage[0]),
        source=source,
    )


async def stream_simulated(
    server_url: str,
    token: str,
    tube_id: str,
    *,
    scene: SceneParams | None = None,
    sensor: SensorParams | None = None,
    mover: MoverParams | None = None,
    seed: int = 0,
    changes: Sequence[Change] = (),
    run_id: str | None = None,
    **stream_options: Any,
) -> StreamResult:
    """Simulate one run (tubewatch.simulate) and stream it (see :func:`stream_run`).

    scene, sensor, mover: SceneParams, SensorParams, MoverParams; None takes their defaults.
    """
    from tubewatch.simulate import MoverParams, SceneParams, SensorParams, simulate_run

    run = await asyncio.to_thread(
        simulate_run,
        scene if scene is not None else SceneParams(),
        sensor if sensor is not None else SensorParams(),
        mover if mover is not None else MoverParams(),
        seed,
        changes=changes,
    )
    header = header_for_simulation(
        run, tube_id=tube_id, run_id=run_id, source=f"simulate seed={seed}"
    )
    return await stream_run(
        server_url, token, tube_id, run.lines, run.odometry, header, **stream_options
    )


def _new_run_id() -> str:
    return "run-" + uuid.uuid4().hex[:20]


class MoverOptions(BaseModel):
    """The options of ``tubewatch mover`` (one of simulate / rosbag); see build_mover_parser."""

    model_config = ConfigDict(frozen=True, extra="ignore")

    server: str
    token: str = Field(min_length=1)
    tube: str = Field(min_length=1)
    simulate: bool = False
    rosbag: Path | None = None
    speed: float | None = Field(None, gt=0.0)
    run_id: str | None = None
    scan_topic: str | None = None
    odom_topic: str | None = None
    max_reconnects: int = Field(10, ge=0)
    # Simulator options (with --simulate).
    seed: int = 0
    scene: Literal["corridor", "tube"] = "corridor"
    length_m: float | None = Field(None, gt=0.0)
    chainage_m: float = 0.0
    mover_speed_mps: float = Field(0.3, gt=0.0)
    rotation_hz: float = Field(20.0, gt=0.0)
    start_time_s: float = 0.0

    @model_validator(mode="after")
    def _one_source(self) -> MoverOptions:
        if self.simulate == (self.rosbag is not None):
            raise ValueError("give exactly one of --simulate and --rosbag FILE")
        return self


def build_mover_parser() -> argparse.ArgumentParser:
    """The ``tubewatch mover`` options (main_mover parses a list of strings with it)."""
    from apps.conventions import EXIT_CODES_HELP, HelpFormatter, add_json_options
    from apps.simulate_cli import add_scene_arguments

    parser = argparse.ArgumentParser(
        prog="tubewatch mover",
        description="Stream a run (simulated or from a ROS bag) to a TubeWatch server, then "
        "say which segments it stored and which it left partial, and why.",
        epilog=EXIT_CODES_HELP,
        formatter_class=HelpFormatter,
    )
    parser.add_argument("--server", required=True, help="server URL, http(s):// or ws(s)://")
    parser.add_argument(
        "--token",
        default=os.environ.get("TUBEWATCH_TOKEN", ""),
        help="the mover's bearer token (default: $TUBEWATCH_TOKEN)",
    )
    parser.add_argument("--tube", required=True, help="tube id")
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--simulate", action="store_true", help="stream a simulated run")
    source.add_argument("--rosbag", type=Path, metavar="FILE", help="replay a ROS1/ROS2 bag")
    parser.add_argument(
        "--pace",
        "--speed",  # the old spelling
        dest="speed",
        type=float,
        default=None,
        metavar="FACTOR",
        help="1 = real time, 10 = ten times faster; default: as fast as the link takes",
    )
    parser.add_argument("--run-id", default=None, help="resume or name a run (default: new)")
    parser.add_argument("--scan-topic", default=None, help="LaserScan topic (bag)")
    parser.add_argument("--odom-topic", default=None, help="Odometry topic (bag)")
    parser.add_argument(
        "--max-reconnects", type=int, default=10, help="failed connections before giving up"
    )
    add_json_options(parser)
    sim = parser.add_argument_group(
        "simulator options (with --simulate; the run starts and ends "
        f"{SIMULATED_RUN_MARGIN_M:g} m beyond the scene, so it covers a segment of the scene's "
        "length)"
    )
    add_scene_arguments(sim)
    sim.add_argument(
        "--start-time",
        "--start-time-s",
        dest="start_time_s",
        metavar="S",
        type=float,
        default=0.0,
        help="time of the first line, s",
    )
    return parser


def _print_progress() -> ProgressFn:
    last = [-1]

    def report(fraction: float, stage: str) -> None:
        tenth = int(fraction * 10)
        if tenth != last[0]:
            last[0] = tenth
            print(f"mover: {stage} {fraction:.0%} stored", file=sys.stderr)

    return report


def _options(args: MoverOptions | Sequence[str] | Mapping[str, Any] | Any) -> MoverOptions:
    if isinstance(args, MoverOptions):
        return args
    if isinstance(args, Mapping):
        return MoverOptions.model_validate(args)
    if isinstance(args, Sequence) and not isinstance(args, str):
        return MoverOptions.model_validate(vars(build_mover_parser().parse_args(list(args))))
    return MoverOptions.model_validate(vars(args))


def simulated_mover(length_m: float, speed_mps: float, start_time_s: float = 0.0) -> MoverParams:
    """The mover of a simulated run over a scene of ``length_m``: from
    SIMULATED_RUN_MARGIN_M before it to as far beyond it."""
    from tubewatch.simulate import MoverParams

    return MoverParams(
        speed_mps=speed_mps,
        start_time_s=start_time_s,
        start_m=-SIMULATED_RUN_MARGIN_M,
        end_m=length_m + SIMULATED_RUN_MARGIN_M,
    )


async def _stream(options: MoverOptions, stream_options: dict[str, Any]) -> StreamResult:
    if options.rosbag is not None:
        return await stream_rosbag(
            options.server,
            options.token,
            options.tube,
            options.rosbag,
            scan_topic=options.scan_topic,
            odom_topic=options.odom_topic,
            run_id=options.run_id,
            **stream_options,
        )
    from tubewatch.simulate import SceneParams, SensorParams

    scene_values: dict[str, Any] = {"kind": options.scene, "chainage_m": options.chainage_m}
    if options.length_m is not None:
        scene_values["length_m"] = options.length_m
    scene = SceneParams.model_validate(scene_values)
    return await stream_simulated(
        options.server,
        options.token,
        options.tube,
        scene=scene,
        sensor=SensorParams(rotation_hz=options.rotation_hz),
        mover=simulated_mover(scene.length_m, options.mover_speed_mps, options.start_time_s),
        seed=options.seed,
        run_id=options.run_id,
        **stream_options,
    )


def api_url(server_url: str, path: str) -> str:
    """An API URL on the server a stream URL names: ws(s) becomes http(s), the stream's path
    is replaced by ``path`` (under /api/v1)."""
    parts = urlsplit(server_url)
    scheme = {"ws": "http", "wss": "https", "http": "http", "https": "https"}[parts.scheme]
    prefix = parts.path.removesuffix("/stream/mover").rstrip("/")
    if not prefix.endswith("/api/v1"):
        prefix = prefix.removesuffix("/") + "/api/v1"
    return urlunsplit((scheme, parts.netloc, prefix + path, "", ""))


def fetch_run_report(server_url: str, token: str, run_id: str) -> dict[str, Any]:
    """What the server stored of a run (``GET /api/v1/runs/{id}``); raises on any failure."""
    import httpx

    response = httpx.get(
        api_url(server_url, f"/runs/{run_id}"),
        headers={"Authorization": f"Bearer {token}"},
        timeout=30.0,
    )
    response.raise_for_status()
    report: dict[str, Any] = response.json()
    return report


def describe_report(report: dict[str, Any]) -> list[str]:
    """Lines saying which segments a run stored and which it left partial, and why."""
    lines = []
    for seg in report.get("segments", []):
        if seg.get("stored"):
            queued = seg.get("comparison_id")
            what = f"comparison {queued} queued" if queued else f"its {seg.get('kind', 'scan')}"
            lines.append(f"  segment {seg['name']}: stored as scan {seg.get('scan_id')} ({what})")
        elif seg.get("partial"):
            lines.append(f"  segment {seg['name']}: left partial, not stored: {seg.get('reason')}")
        else:
            lines.append(f"  segment {seg['name']}: not stored: {seg.get('note', '')}")
    if report.get("warning"):
        lines.append(f"  {report['warning']}")
    return lines


def main_mover(args: MoverOptions | Sequence[str] | Mapping[str, Any] | Any) -> int:
    """Run ``tubewatch mover``; args: the command's argv after "mover", or parsed options
    (a MoverOptions, a mapping, or an argparse namespace with the same names).

    Returns the exit code (apps.conventions): 0 when the run is stored and stored something,
    2 for bad options, 3 for a bag that cannot be read, 4 when the run could not be delivered
    or the server stored none of its segments.
    """
    from apps.conventions import Exit, emit_json
    from tubewatch.io.rosbag import RosbagError

    json_to: list[str] = []
    if isinstance(args, Sequence) and not isinstance(args, str):
        parsed = build_mover_parser().parse_args(list(args))
        json_to = [t for t in (parsed.json, parsed.json_out) if t]
        args = vars(parsed)
    try:
        options = _options(args)
    except ValueError as err:
        print(f"mover: bad options: {err}", file=sys.stderr)
        return Exit.USAGE
    if options.simulate and importlib.util.find_spec("open3d") is None:
        # tubewatch[mover] streams bags; the simulator casts its rays with Open3D.
        print(
            "mover: --simulate needs Open3D, which tubewatch[mover] leaves out: "
            "pip install 'tubewatch[mover,core]' (or stream a bag with --rosbag)",
            file=sys.stderr,
        )
        return Exit.USAGE
    stream_options: dict[str, Any] = {
        "speed_factor": options.speed,
        "max_reconnects": options.max_reconnects,
        "on_progress": _print_progress(),
    }
    try:
        result = asyncio.run(_stream(options, stream_options))
    except (RosbagError, FileNotFoundError) as err:
        print(f"mover: {err}", file=sys.stderr)
        return Exit.BAD_INPUT
    except (StreamError, ValueError) as err:
        print(f"mover: {err}", file=sys.stderr)
        return Exit.NOT_FINISHED
    out = sys.stderr if "-" in json_to else sys.stdout
    print(
        f"mover: run {result.run_id} delivered: {result.last_sequence} frames, "
        f"{result.bytes_sent / 1e6:.1f} MB sent, {result.frames_resent} resent, "
        f"{result.reconnects} reconnects, {result.duration_s:.1f} s",
        file=out,
    )
    code = Exit.OK
    report: dict[str, Any] | None = None
    try:
        report = fetch_run_report(options.server, options.token, result.run_id)
    except Exception as err:  # the run is stored; only the report is missing
        print(f"mover: could not read what the server stored of the run: {err}", file=sys.stderr)
    if report is not None:
        print(
            f"mover: the server stored {report.get('segments_done', 0)} segment(s), left "
            f"{report.get('segments_partial', 0)} partial",
            file=out,
        )
        for line in describe_report(report):
            print(line, file=out)
        if not report.get("segments_done"):
            code = Exit.NOT_FINISHED
    emit_json(
        {
            "run_id": result.run_id,
            "frames": result.last_sequence,
            "bytes_sent": result.bytes_sent,
            "frames_resent": result.frames_resent,
            "reconnects": result.reconnects,
            "duration_s": result.duration_s,
            "server": report,
        },
        json_to,
    )
    return int(code)
