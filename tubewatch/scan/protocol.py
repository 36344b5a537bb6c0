"""The mover's streaming protocol, version 1: binary frames over a WebSocket.

The mover (a Jetson on the rail mover, linked over wireless, Section 3.2 of the seed paper)
sends a run header, then scan lines and odometry samples as they are measured, then an
end-of-run frame. The server answers with ACK (the last sequence number it has stored),
RESUME (where to continue after a reconnect) and ERROR (a code and a message naming the
problem). docs/stream-protocol.md is the specification; this module is its reference.

Every frame is a fixed little-endian header followed by the payload::

    magic b"TWSP" | version u8 | type u8 | flags u16 | sequence u64 | payload length u32

Pure: bytes and numpy arrays in, typed frames out. No network code lives here.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
import struct
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from enum import IntEnum
from typing import TYPE_CHECKING, Literal

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from tubewatch.scan.assemble import AssembleParams, MountParams, check_odometry
from tubewatch.scan.geometry import SensorSpec
from tubewatch.scan.types import IDENTITY_4X4, Odometry, RigidMatrix4, ScanLine

if TYPE_CHECKING:
    from tubewatch.io.rosbag import RosbagRun

MAGIC = b"TWSP"
VERSION = 1
HEADER = struct.Struct("<4sBBHQI")
HEADER_SIZE = HEADER.size  # 20 bytes
MAX_SEQUENCE = 2**64 - 1

DEFAULT_MAX_BEAMS = 65_536
"""Beams per scan line beyond which a frame is refused (the prototype has 3750, Eq. 1)."""
DEFAULT_MAX_PAYLOAD_BYTES = 1 << 20
"""Payload size beyond which a frame is refused before it is read (1 MiB)."""
MAX_ERROR_MESSAGE_BYTES = 4096

_SCAN_FIXED = struct.Struct("<ddddI")  # timestamp, angle_min, angle_increment, time_increment, n
_ODOMETRY_FIXED = struct.Struct("<dd")  # timestamp, chainage
_ATTITUDE = struct.Struct("<4d")  # w, x, y, z
_SEQUENCE_PAYLOAD = struct.Struct("<Q")
_ERROR_CODE = struct.Struct("<H")

# Flag bits, per frame type. Bits not listed for a type must be zero.
FLAG_INTENSITIES = 0x1  # SCAN_LINE: float32[n] intensities follow the ranges
FLAG_TIME_INCREMENT = 0x2  # SCAN_LINE: the time_increment field is meaningful
FLAG_ATTITUDE = 0x1  # ODOMETRY: float64[4] attitude w, x, y, z follows
FLAG_RETRYABLE = 0x1  # ERROR: the mover may reconnect and resume (else it must stop)

# An IMU quaternion farther than this from unit norm is not an attitude.
_QUATERNION_NORM_TOLERANCE = 1e-3


class FrameType(IntEnum):
    """The frame types of version 1; mover frames below 16, server frames from 16."""

    RUN_HEADER = 1
    SCAN_LINE = 2
    ODOMETRY = 3
    END_OF_RUN = 4
    ACK = 16
    ERROR = 17
    RESUME = 18


MOVER_FRAME_TYPES = frozenset(
    {FrameType.RUN_HEADER, FrameType.SCAN_LINE, FrameType.ODOMETRY, FrameType.END_OF_RUN}
)
SERVER_FRAME_TYPES = frozenset({FrameType.ACK, FrameType.ERROR, FrameType.RESUME})
_ALLOWED_FLAGS = {
    FrameType.RUN_HEADER: 0,
    FrameType.SCAN_LINE: FLAG_INTENSITIES | FLAG_TIME_INCREMENT,
    FrameType.ODOMETRY: FLAG_ATTITUDE,
    FrameType.END_OF_RUN: 0,
    FrameType.ACK: 0,
    FrameType.ERROR: FLAG_RETRYABLE,
    FrameType.RESUME: 0,
}


class ErrorCode(IntEnum):
    """Why a frame or a stream was refused (the ERROR frame's code)."""

    TRUNCATED = 1
    BAD_MAGIC = 2
    UNKNOWN_VERSION = 3
    UNKNOWN_TYPE = 4
    LENGTH_MISMATCH = 5
    TOO_LARGE = 6
    BAD_VALUE = 7
    BAD_FLAGS = 8
    BAD_HEADER = 9
    SEQUENCE_GAP = 10
    TIME_BACKWARDS = 11
    OUT_OF_ORDER = 12
    WRONG_ROLE = 13
    UNAUTHORIZED = 14
    RUN_MISMATCH = 15
    SERVER_ERROR = 16
    RATE_LIMITED = 17


class ProtocolError(ValueError):
    """A frame or a stream breaks the protocol; ``code`` says how, ``message`` where."""

    def __init__(self, code: ErrorCode, message: str) -> None:
        super().__init__(f"{code.name}: {message}")
        self.code = code
        self.message = message


# --- the run header ------------------------------------------------------------------------


RUN_ID_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
"""A run id: safe as a file name (the server keeps a folder per run)."""


class SensorModel(BaseModel):
    """The 2D LiDAR as the run header describes it; defaults are the seed paper's prototype."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    model: str = Field("tubewatch-2d-prototype", min_length=1, max_length=128)
    rotation_hz: float = Field(20.0, gt=0.0, le=1000.0)  # [Hz] scan lines per second
    pulse_rate_hz: float = Field(75_000.0, gt=0.0, le=1e8)  # [Hz] beams per second, Eq. (1)
    fov_rad: float = Field(math.pi, gt=0.0, le=2.0 * math.pi)  # [rad] +-90 deg, Section 3.1
    min_range_m: float = Field(0.05, ge=0.0)  # [m]
    max_range_m: float = Field(10.0, gt=0.0)  # [m]

    @model_validator(mode="after")
    def _ranges_ordered(self) -> SensorModel:
        if self.min_range_m >= self.max_range_m:
            raise ValueError(
                f"min_range_m {self.min_range_m} must be below max_range_m {self.max_range_m}"
            )
        return self


class RunHeader(BaseModel):
    """What the server needs to know before the first scan line (the RUN_HEADER payload).

    run_id: chosen by the mover, unique per run; a reconnect sends the same id to resume.
    direction: +1 if chainage grows as the mover travels, -1 if it shrinks.
    T_body_sensor: 4x4 rigid transform, metres, mapping sensor-frame points into the mover's
        body frame (row-major nested lists in JSON), as ``assemble.MountParams.matrix``.
    start_chainage_m: the encoder's chainage when the run began.
    """

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    run_id: str
    tube_id: str = Field(min_length=1, max_length=128)
    direction: Literal[1, -1]
    sensor: SensorModel = SensorModel()
    T_body_sensor: RigidMatrix4 = IDENTITY_4X4
    start_chainage_m: float
    source: str = Field("", max_length=256)  # free text, e.g. "simulate" or a bag's name

    @field_validator("run_id")
    @classmethod
    def _run_id_safe(cls, value: str) -> str:
        if not RUN_ID_PATTERN.match(value):
            raise ValueError(
                f"run_id {value!r} must be 1-64 characters of A-Z a-z 0-9 _ . - "
                "starting with a letter or digit"
            )
        return value

    def mount_matrix(self) -> NDArray[np.float64]:
        """T_body_sensor as a (4, 4) float64 array."""
        return np.asarray(self.T_body_sensor, dtype=np.float64)

    def sensor_spec(self) -> SensorSpec:
        """The scanner as this header states it: its mount (the axis) and its sensor. The run's
        points are assembled through this mount, so the axis is where the scanner is in them."""
        return SensorSpec(
            T_body_sensor=self.T_body_sensor,
            fov_deg=min(360.0, math.degrees(self.sensor.fov_rad)),
            rotation_hz=self.sensor.rotation_hz,
            pulse_rate_hz=self.sensor.pulse_rate_hz,
        )

    def assemble_params(self) -> AssembleParams:
        """The assembly parameters this run's sensor and mount imply (deskew on)."""
        return AssembleParams(
            mount=MountParams(matrix=self.T_body_sensor),
            min_range_m=self.sensor.min_range_m,
            max_range_m=self.sensor.max_range_m,
            pulse_rate_hz=self.sensor.pulse_rate_hz,
        )


# --- typed frames -----------------------------------------------------------------------------


@dataclass(frozen=True)
class RunHeaderFrame:
    """Opens every connection; always sequence 0."""

    sequence: int
    header: RunHeader


@dataclass(frozen=True, eq=False)
class ScanLineFrame:
    """One scan line; ``line.ranges_m`` (K,) float32, ``line.intensities`` (K,) or None."""

    sequence: int
    line: ScanLine


@dataclass(frozen=True)
class OdometryFrame:
    """One odometry sample: seconds, metres of chainage, optional IMU attitude (w, x, y, z)."""

    sequence: int
    timestamp_s: float
    chainage_m: float
    attitude_wxyz: tuple[float, float, float, float] | None = None


@dataclass(frozen=True)
class EndOfRunFrame:
    """The mover has sent everything; its sequence number is the run's last."""

    sequence: int


@dataclass(frozen=True)
class AckFrame:
    """Server: every frame up to and including ``last_stored_sequence`` is stored."""

    last_stored_sequence: int
    sequence: int = 0


@dataclass(frozen=True)
class ResumeFrame:
    """Server, after a RUN_HEADER: continue with ``last_stored_sequence + 1``."""

    last_stored_sequence: int
    sequence: int = 0


@dataclass(frozen=True)
class ErrorFrame:
    """Server: a refusal; ``retryable`` means reconnect and resume, else stop."""

    code: ErrorCode
    message: str
    retryable: bool = False
    sequence: int = 0


Frame = (
    RunHeaderFrame
    | ScanLineFrame
    | OdometryFrame
    | EndOfRunFrame
    | AckFrame
    | ResumeFrame
    | ErrorFrame
)


# --- encoding ---------------------------------------------------------------------------------


def _check_sequence(sequence: int) -> None:
    if not 0 <= sequence <= MAX_SEQUENCE:
        raise ProtocolError(ErrorCode.BAD_VALUE, f"sequence {sequence} is outside 0..2**64-1")


def _check_finite(name: str, value: float, sequence: int) -> None:
    if not math.isfinite(value):
        raise ProtocolError(ErrorCode.BAD_VALUE, f"{name} is {value} in frame #{sequence}")


def _frame(frame_type: FrameType, flags: int, sequence: int, payload: list[bytes]) -> bytes:
    _check_sequence(sequence)
    length = sum(len(p) for p in payload)
    return b"".join([HEADER.pack(MAGIC, VERSION, frame_type, flags, sequence, length), *payload])


def encode_run_header(header: RunHeader) -> bytes:
    """RUN_HEADER: the header as compact UTF-8 JSON, sequence 0."""
    return _frame(FrameType.RUN_HEADER, 0, 0, [header.model_dump_json().encode()])


def _check_scan_line(line: ScanLine, sequence: int, max_beams: int) -> None:
    _check_finite("timestamp_s", line.timestamp_s, sequence)
    _check_finite("angle_min_rad", line.angle_min_rad, sequence)
    _check_finite("angle_increment_rad", line.angle_increment_rad, sequence)
    if line.time_increment_s is not None:
        _check_finite("time_increment_s", line.time_increment_s, sequence)
        if line.time_increment_s < 0:
            raise ProtocolError(
                ErrorCode.BAD_VALUE,
                f"time_increment_s {line.time_increment_s} is negative in frame #{sequence}",
            )
    n = len(line.ranges_m)
    if n > max_beams:
        raise ProtocolError(
            ErrorCode.TOO_LARGE, f"{n} beams in frame #{sequence} exceed the limit {max_beams}"
        )
    if n > 1 and line.angle_increment_rad == 0.0:
        raise ProtocolError(
            ErrorCode.BAD_VALUE, f"angle_increment_rad is 0 for {n} beams in frame #{sequence}"
        )


def encode_scan_line(sequence: int, line: ScanLine, *, max_beams: int = DEFAULT_MAX_BEAMS) -> bytes:
    """SCAN_LINE: fixed fields, then ranges float32[n], then intensities float32[n] if any."""
    ranges = np.asarray(line.ranges_m)
    if ranges.ndim != 1:
        raise ProtocolError(ErrorCode.BAD_VALUE, f"ranges_m must be 1-D, got shape {ranges.shape}")
    _check_scan_line(line, sequence, max_beams)
    flags = 0
    parts = [b"", np.ascontiguousarray(ranges, dtype="<f4").tobytes()]
    if line.intensities is not None:
        intensities = np.asarray(line.intensities)
        if intensities.shape != ranges.shape:
            raise ProtocolError(
                ErrorCode.BAD_VALUE,
                f"intensities shape {intensities.shape} != ranges shape {ranges.shape}",
            )
        flags |= FLAG_INTENSITIES
        parts.append(np.ascontiguousarray(intensities, dtype="<f4").tobytes())
    time_increment = 0.0
    if line.time_increment_s is not None:
        flags |= FLAG_TIME_INCREMENT
        time_increment = line.time_increment_s
    parts[0] = _SCAN_FIXED.pack(
        line.timestamp_s, line.angle_min_rad, line.angle_increment_rad, time_increment, len(ranges)
    )
    return _frame(FrameType.SCAN_LINE, flags, sequence, parts)


def _check_attitude(attitude: tuple[float, ...], sequence: int) -> None:
    if not all(math.isfinite(a) for a in attitude):
        raise ProtocolError(ErrorCode.BAD_VALUE, f"attitude {attitude} in frame #{sequence}")
    norm = math.sqrt(sum(a * a for a in attitude))
    if abs(norm - 1.0) > _QUATERNION_NORM_TOLERANCE:
        raise ProtocolError(
            ErrorCode.BAD_VALUE,
            f"attitude quaternion has norm {norm:.6f}, not 1, in frame #{sequence}",
        )


def encode_odometry(
    sequence: int,
    timestamp_s: float,
    chainage_m: float,
    attitude_wxyz: tuple[float, float, float, float] | NDArray[np.float64] | None = None,
) -> bytes:
    """ODOMETRY: timestamp float64 [s], chainage float64 [m], attitude float64[4] if given."""
    _check_finite("timestamp_s", timestamp_s, sequence)
    _check_finite("chainage_m", chainage_m, sequence)
    parts = [_ODOMETRY_FIXED.pack(timestamp_s, chainage_m)]
    flags = 0
    if attitude_wxyz is not None:
        q = tuple(float(a) for a in np.asarray(attitude_wxyz, dtype=np.float64).reshape(-1))
        if len(q) != 4:
            raise ProtocolError(ErrorCode.BAD_VALUE, f"attitude needs 4 values, got {len(q)}")
        _check_attitude(q, sequence)
        flags |= FLAG_ATTITUDE
        parts.append(_ATTITUDE.pack(*q))
    return _frame(FrameType.ODOMETRY, flags, sequence, parts)


def encode_end_of_run(sequence: int) -> bytes:
    """END_OF_RUN: empty payload."""
    return _frame(FrameType.END_OF_RUN, 0, sequence, [])


def encode_ack(last_stored_sequence: int) -> bytes:
    """ACK: uint64 last stored sequence number."""
    _check_sequence(last_stored_sequence)
    return _frame(FrameType.ACK, 0, 0, [_SEQUENCE_PAYLOAD.pack(last_stored_sequence)])


def encode_resume(last_stored_sequence: int) -> bytes:
    """RESUME: uint64 last stored sequence number (0: nothing but the header)."""
    _check_sequence(last_stored_sequence)
    return _frame(FrameType.RESUME, 0, 0, [_SEQUENCE_PAYLOAD.pack(last_stored_sequence)])


def encode_error(code: ErrorCode, message: str, *, retryable: bool = False) -> bytes:
    """ERROR: uint16 code, then the message as UTF-8 (cut to 4096 bytes)."""
    text = message.encode()[:MAX_ERROR_MESSAGE_BYTES]
    flags = FLAG_RETRYABLE if retryable else 0
    return _frame(FrameType.ERROR, flags, 0, [_ERROR_CODE.pack(int(code)), text])


def encode_frame(frame: Frame) -> bytes:
    """Any typed frame to bytes (dispatches to the ``encode_*`` functions)."""
    match frame:
        case RunHeaderFrame():
            return encode_run_header(frame.header)
        case ScanLineFrame():
            return encode_scan_line(frame.sequence, frame.line)
        case OdometryFrame():
            return encode_odometry(
                frame.sequence, frame.timestamp_s, frame.chainage_m, frame.attitude_wxyz
            )
        case EndOfRunFrame():
            return encode_end_of_run(frame.sequence)
        case AckFrame():
            return encode_ack(frame.last_stored_sequence)
        case ResumeFrame():
            return encode_resume(frame.last_stored_sequence)
        case ErrorFrame():
            return encode_error(frame.code, frame.message, retryable=frame.retryable)
    raise TypeError(f"not a frame: {type(frame).__name__}")


# --- decoding ---------------------------------------------------------------------------------


def _validation_summary(err: ValidationError) -> str:
    return "; ".join(
        f"{'.'.join(str(part) for part in e['loc']) or 'header'}: {e['msg']}" for e in err.errors()
    )


def _expect_length(kind: str, payload: memoryview, expected: int, sequence: int) -> None:
    if len(payload) != expected:
        raise ProtocolError(
            ErrorCode.LENGTH_MISMATCH,
            f"{kind} frame #{sequence} has a {len(payload)}-byte payload, expected {expected}",
        )


def _decode_run_header(payload: memoryview, sequence: int) -> RunHeaderFrame:
    if sequence != 0:
        raise ProtocolError(ErrorCode.BAD_VALUE, f"RUN_HEADER must have sequence 0, got {sequence}")
    try:
        document = json.loads(bytes(payload).decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ProtocolError(ErrorCode.BAD_HEADER, f"run header is not UTF-8 JSON: {err}") from None
    try:
        header = RunHeader.model_validate(document)
    except ValidationError as err:
        raise ProtocolError(
            ErrorCode.BAD_HEADER, f"run header: {_validation_summary(err)}"
        ) from None
    return RunHeaderFrame(sequence, header)


def _decode_scan_line(
    payload: memoryview, flags: int, sequence: int, max_beams: int
) -> ScanLineFrame:
    if len(payload) < _SCAN_FIXED.size:
        raise ProtocolError(
            ErrorCode.TRUNCATED,
            f"SCAN_LINE frame #{sequence} payload of {len(payload)} bytes is shorter than its "
            f"{_SCAN_FIXED.size}-byte fixed part",
        )
    timestamp, angle_min, angle_increment, time_increment, n = _SCAN_FIXED.unpack_from(payload)
    if n > max_beams:
        raise ProtocolError(
            ErrorCode.TOO_LARGE, f"{n} beams in frame #{sequence} exceed the limit {max_beams}"
        )
    arrays = 2 if flags & FLAG_INTENSITIES else 1
    _expect_length("SCAN_LINE", payload, _SCAN_FIXED.size + 4 * n * arrays, sequence)
    offset = _SCAN_FIXED.size
    # Copies (15 kB for 3750 beams) so lines never pin the frame's buffer or stay read-only.
    ranges = np.frombuffer(payload, dtype="<f4", count=n, offset=offset).astype(np.float32)
    intensities = None
    if flags & FLAG_INTENSITIES:
        intensities = np.frombuffer(payload, dtype="<f4", count=n, offset=offset + 4 * n).astype(
            np.float32
        )
    line = ScanLine(
        timestamp_s=timestamp,
        angle_min_rad=angle_min,
        angle_increment_rad=angle_increment,
        ranges_m=ranges,
        intensities=intensities,
        time_increment_s=time_increment if flags & FLAG_TIME_INCREMENT else None,
    )
    _check_scan_line(line, sequence, max_beams)
    return ScanLineFrame(sequence, line)


def _decode_odometry(payload: memoryview, flags: int, sequence: int) -> OdometryFrame:
    expected = _ODOMETRY_FIXED.size + (_ATTITUDE.size if flags & FLAG_ATTITUDE else 0)
    _expect_length("ODOMETRY", payload, expected, sequence)
    timestamp, chainage = _ODOMETRY_FIXED.unpack_from(payload)
    _check_finite("timestamp_s", timestamp, sequence)
    _check_finite("chainage_m", chainage, sequence)
    attitude = None
    if flags & FLAG_ATTITUDE:
        attitude = _ATTITUDE.unpack_from(payload, _ODOMETRY_FIXED.size)
        _check_attitude(attitude, sequence)
    return OdometryFrame(sequence, timestamp, chainage, attitude)


def _decode_sequence_payload(kind: str, payload: memoryview, sequence: int) -> int:
    _expect_length(kind, payload, _SEQUENCE_PAYLOAD.size, sequence)
    (value,) = _SEQUENCE_PAYLOAD.unpack_from(payload)
    return int(value)


def _decode_error(payload: memoryview, flags: int, sequence: int) -> ErrorFrame:
    if len(payload) < _ERROR_CODE.size:
        raise ProtocolError(ErrorCode.TRUNCATED, f"ERROR frame has {len(payload)} payload bytes")
    (raw_code,) = _ERROR_CODE.unpack_from(payload)
    try:
        code = ErrorCode(raw_code)
    except ValueError:
        # A newer server may know codes this client does not; keep the message, not the code.
        code = ErrorCode.SERVER_ERROR
    message = bytes(payload[_ERROR_CODE.size :]).decode("utf-8", errors="replace")
    return ErrorFrame(code, message, bool(flags & FLAG_RETRYABLE), sequence)


def decode_frame(
    data: bytes | bytearray | memoryview,
    *,
    max_payload_bytes: int = DEFAULT_MAX_PAYLOAD_BYTES,
    max_beams: int = DEFAULT_MAX_BEAMS,
) -> Frame:
    """Parse one whole frame (a WebSocket binary message); raise ProtocolError if it is bad.

    Checks run cheapest first, and the declared payload length is refused against
    ``max_payload_bytes`` before the payload is looked at.
    """
    view = memoryview(data).cast("B")
    if len(view) < HEADER_SIZE:
        raise ProtocolError(
            ErrorCode.TRUNCATED, f"frame of {len(view)} bytes is shorter than the header"
        )
    magic, version, raw_type, flags, sequence, length = HEADER.unpack_from(view)
    if magic != MAGIC:
        raise ProtocolError(ErrorCode.BAD_MAGIC, f"magic {bytes(magic)!r} is not {MAGIC!r}")
    if version != VERSION:
        raise ProtocolError(
            ErrorCode.UNKNOWN_VERSION, f"protocol version {version}; this side speaks {VERSION}"
        )
    try:
        frame_type = FrameType(raw_type)
    except ValueError:
        raise ProtocolError(ErrorCode.UNKNOWN_TYPE, f"frame type {raw_type}") from None
    if length > max_payload_bytes:
        raise ProtocolError(
            ErrorCode.TOO_LARGE,
            f"{frame_type.name} frame #{sequence} declares {length} payload bytes, "
            f"limit {max_payload_bytes}",
        )
    actual = len(view) - HEADER_SIZE
    if actual < length:
        raise ProtocolError(
            ErrorCode.TRUNCATED,
            f"{frame_type.name} frame #{sequence} declares {length} payload bytes, has {actual}",
        )
    if actual > length:
        raise ProtocolError(
            ErrorCode.LENGTH_MISMATCH,
            f"{frame_type.name} frame #{sequence} has {actual - length} bytes after its payload",
        )
    if flags & ~_ALLOWED_FLAGS[frame_type]:
        raise ProtocolError(
            ErrorCode.BAD_FLAGS, f"{frame_type.name} frame #{sequence} has flags {flags:#06x}"
        )
    payload = view[HEADER_SIZE:]
    match frame_type:
        case FrameType.RUN_HEADER:
            return _decode_run_header(payload, sequence)
        case FrameType.SCAN_LINE:
            return _decode_scan_line(payload, flags, sequence, max_beams)
        case FrameType.ODOMETRY:
            return _decode_odometry(payload, flags, sequence)
        case FrameType.END_OF_RUN:
            _expect_length("END_OF_RUN", payload, 0, sequence)
            return EndOfRunFrame(sequence)
        case FrameType.ACK:
            return AckFrame(_decode_sequence_payload("ACK", payload, sequence), sequence)
        case FrameType.RESUME:
            return ResumeFrame(_decode_sequence_payload("RESUME", payload, sequence), sequence)
        case FrameType.ERROR:
            return _decode_error(payload, flags, sequence)
    raise AssertionError(frame_type)  # every FrameType is handled above


# --- stream validation ------------------------------------------------------------------------


@dataclass(frozen=True)
class StreamState:
    """What a server must remember of a run to validate the rest of it (e.g. after a restart).

    next_sequence: the sequence number of the next new data frame (1 at the start of a run).
    last_scan_time_s / last_odometry_time_s: timestamps of the last accepted frames, or None.
    ended: END_OF_RUN has been accepted.
    """

    next_sequence: int = 1
    last_scan_time_s: float | None = None
    last_odometry_time_s: float | None = None
    ended: bool = False


class StreamValidator:
    """Checks one connection's frames, in arrival order, against the protocol's stream rules.

    A connection opens with RUN_HEADER (sequence 0). Data frames then carry consecutive
    sequence numbers: one below ``next_sequence`` is a duplicate from a resume and is
    ignored (``check`` returns False), one above it is a gap (error). Scan-line timestamps
    must never decrease, odometry timestamps must increase strictly (as the assembler
    needs). Server frames are the wrong role.
    Start a new validator per connection from the last one's ``state`` (or the server's
    stored state) so a resumed run is checked as one stream.
    """

    def __init__(self, state: StreamState | None = None) -> None:
        self._state = state or StreamState()
        self._seen_header = False

    @property
    def state(self) -> StreamState:
        return self._state

    def check(self, frame: Frame) -> bool:
        """True: a new frame to process; False: a duplicate to ignore. Raises ProtocolError."""
        if isinstance(frame, AckFrame | ResumeFrame | ErrorFrame):
            raise ProtocolError(
                ErrorCode.WRONG_ROLE, f"{type(frame).__name__} is a server frame; movers send data"
            )
        if isinstance(frame, RunHeaderFrame):
            if self._seen_header:
                raise ProtocolError(ErrorCode.OUT_OF_ORDER, "a second RUN_HEADER on one connection")
            self._seen_header = True
            return True
        kind = type(frame).__name__
        if not self._seen_header:
            raise ProtocolError(
                ErrorCode.OUT_OF_ORDER, f"{kind} #{frame.sequence} before the RUN_HEADER"
            )
        state = self._state
        if frame.sequence < state.next_sequence:
            return False
        if frame.sequence > state.next_sequence:
            raise ProtocolError(
                ErrorCode.SEQUENCE_GAP,
                f"{kind} #{frame.sequence} arrived, expected #{state.next_sequence}",
            )
        if state.ended:
            raise ProtocolError(
                ErrorCode.OUT_OF_ORDER, f"{kind} #{frame.sequence} after END_OF_RUN"
            )
        scan_time, odometry_time = state.last_scan_time_s, state.last_odometry_time_s
        if isinstance(frame, ScanLineFrame):
            scan_time = self._advance("scan line", frame.line.timestamp_s, scan_time, frame)
        elif isinstance(frame, OdometryFrame):
            # Odometry must advance strictly: two chainages at one instant cannot be interpolated.
            odometry_time = self._advance(
                "odometry", frame.timestamp_s, odometry_time, frame, strict=True
            )
        self._state = StreamState(
            next_sequence=frame.sequence + 1,
            last_scan_time_s=scan_time,
            last_odometry_time_s=odometry_time,
            ended=isinstance(frame, EndOfRunFrame),
        )
        return True

    @staticmethod
    def _advance(
        what: str, time_s: float, last_s: float | None, frame: Frame, *, strict: bool = False
    ) -> float:
        if last_s is not None and (time_s <= last_s if strict else time_s < last_s):
            verb = "does not advance" if time_s == last_s else "goes backwards"
            raise ProtocolError(
                ErrorCode.TIME_BACKWARDS,
                f"{what} time {verb} at #{frame.sequence}: {time_s!r} s after {last_s!r} s",
            )
        return time_s


# --- a run's data frames, as the mover numbers them -----------------------------------------


class RunPlan:
    """A run's data frames in timestamp order; frame k (0-based) has sequence k + 1.

    Frames are encoded only when first sent, so a long run is never held encoded twice.
    At equal timestamps odometry goes first, so a line never waits for its pose. Everything is
    checked here, before a connection is opened, so a run never fails half-way for its data.
    """

    def __init__(self, lines: Sequence[ScanLine], odometry: Odometry) -> None:
        if len(odometry.timestamps_s) == 0 or len(lines) == 0:
            raise ValueError(
                f"a run needs scan lines and odometry, got {len(lines)} lines and "
                f"{len(odometry.timestamps_s)} odometry samples"
            )
        odometry = check_odometry(odometry, unit_tolerance=_QUATERNION_NORM_TOLERANCE)
        t_odo = odometry.timestamps_s
        t_lines = np.array([line.timestamp_s for line in lines], dtype=np.float64)
        if not np.isfinite(t_lines).all():
            raise ValueError("a scan line has a NaN or inf timestamp")
        if len(t_lines) > 1 and (np.diff(t_lines) < 0).any():
            i = int(np.flatnonzero(np.diff(t_lines) < 0)[0]) + 1
            raise ValueError(f"scan line time goes backwards at line {i}")
        for i, line in enumerate(lines):
            try:
                # Encoding checks every field (about 3 us a line); better now than mid-run.
                encode_scan_line(1, line, max_beams=DEFAULT_MAX_BEAMS)
            except ProtocolError as err:
                raise ValueError(f"scan line {i} cannot be sent: {err.message}") from None
        self.lines = lines
        self.odometry = odometry
        times = np.concatenate([t_odo, t_lines])
        kinds = np.concatenate([np.zeros(len(t_odo), np.int8), np.ones(len(t_lines), np.int8)])
        index = np.concatenate([np.arange(len(t_odo)), np.arange(len(t_lines))])
        order = np.lexsort((kinds, times))
        self.times_s = times[order]
        self._kinds = kinds[order]
        self._index = index[order]
        self.end_sequence = len(order) + 1

    def encode(self, sequence: int) -> bytes:
        """The frame with this sequence number (END_OF_RUN for the last)."""
        if sequence == self.end_sequence:
            return encode_end_of_run(sequence)
        k = sequence - 1
        i = int(self._index[k])
        if self._kinds[k] == 0:
            attitude = (
                None if self.odometry.attitude_wxyz is None else self.odometry.attitude_wxyz[i]
            )
            return encode_odometry(
                sequence,
                float(self.odometry.timestamps_s[i]),
                float(self.odometry.chainage_m[i]),
                attitude,
            )
        return encode_scan_line(sequence, self.lines[i], max_beams=DEFAULT_MAX_BEAMS)

    def time_of(self, sequence: int) -> float:
        """The timestamp a frame is due at (END_OF_RUN: the last frame's)."""
        if len(self.times_s) == 0:
            return 0.0
        return float(self.times_s[min(sequence, self.end_sequence - 1) - 1])


def encode_run(lines: Sequence[ScanLine], odometry: Odometry) -> Iterator[bytes]:
    """Every data frame of a run as :func:`stream_run` numbers them: 1, 2, ..., END_OF_RUN."""
    plan = RunPlan(lines, odometry)
    for sequence in range(1, plan.end_sequence + 1):
        yield plan.encode(sequence)


# --- the header of a ROS bag's run ------------------------------------------------------------


def header_for_rosbag(
    run: RosbagRun, *, tube_id: str, run_id: str | None = None, source: str = ""
) -> RunHeader:
    """A run header describing a :class:`tubewatch.io.rosbag.RosbagRun`.

    The sensor model is estimated from the scans: rotation from the median line period,
    pulse rate from the median time_increment (or, without one, from the angle increment
    and rotation, assuming beams fire evenly around the circle), field of view from the
    beams. Without a /tf_static mount the sensor frame is the body frame. The default
    run id is derived from the data, so replaying the same bag again resumes, never
    duplicates.
    """
    lines = run.lines
    if not lines:
        raise ValueError("the bag holds no scan lines")
    times = np.array([line.timestamp_s for line in lines])
    period = float(np.median(np.diff(times))) if len(times) > 1 else 0.05
    rotation_hz = 1.0 / period if period > 0 else 20.0
    increments = [line.time_increment_s for line in lines if line.time_increment_s]
    angle_step = abs(float(np.median([line.angle_increment_rad for line in lines])))
    if increments:
        pulse_rate_hz = 1.0 / float(np.median(increments))
    elif angle_step > 0:
        pulse_rate_hz = rotation_hz * 2.0 * math.pi / angle_step
    else:
        pulse_rate_hz = SensorModel().pulse_rate_hz
    n_beams = max(len(line.ranges_m) for line in lines)
    fov_rad = min(2.0 * math.pi, max(angle_step * max(n_beams - 1, 1), 1e-6))
    chainage = run.odometry.chainage_m
    direction = 1 if chainage[-1] >= chainage[0] else -1
    if run_id is None:
        key = f"{tube_id}|{len(lines)}|{times[0]!r}|{times[-1]!r}|{len(chainage)}|{chainage[0]!r}"
        run_id = "bag-" + hashlib.sha256(key.encode()).hexdigest()[:20]
    mount = run.T_body_sensor if run.T_body_sensor is not None else np.eye(4)
    return RunHeader(
        run_id=run_id,
        tube_id=tube_id,
        direction=direction,
        sensor=SensorModel(
            model=f"ros:{run.scan_topic}",
            rotation_hz=min(rotation_hz, 1000.0),
            pulse_rate_hz=pulse_rate_hz,
            fov_rad=fov_rad,
            min_range_m=run.min_range_m,
            max_range_m=run.max_range_m,
        ),
        T_body_sensor=tuple(tuple(float(v) for v in row) for row in mount),
        start_chainage_m=float(chainage[0]),
        source=source[:256],
    )
