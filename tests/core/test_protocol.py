"""The stream protocol: byte layout, round trips, every refusal, the stream rules, speed."""

from __future__ import annotations

import json
import math
import struct
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tubewatch.scan.protocol import (
    DEFAULT_MAX_BEAMS,
    HEADER_SIZE,
    MAGIC,
    AckFrame,
    EndOfRunFrame,
    ErrorCode,
    ErrorFrame,
    FrameType,
    OdometryFrame,
    ProtocolError,
    ResumeFrame,
    RunHeader,
    RunHeaderFrame,
    ScanLineFrame,
    SensorModel,
    StreamState,
    StreamValidator,
    decode_frame,
    encode_ack,
    encode_end_of_run,
    encode_error,
    encode_frame,
    encode_odometry,
    encode_resume,
    encode_run_header,
    encode_scan_line,
)
from tubewatch.scan.types import ScanLine


def header(**overrides: object) -> RunHeader:
    values: dict[str, object] = {
        "run_id": "run-1",
        "tube_id": "tube-A",
        "direction": 1,
        "start_chainage_m": 1234.5,
    }
    values.update(overrides)
    return RunHeader.model_validate(values)


def line(n: int = 3750, t: float = 10.0, intensities: bool = True) -> ScanLine:
    rng = np.random.default_rng(n)
    ranges = rng.uniform(0.05, 10.0, n).astype(np.float32)
    ranges[::97] = np.nan  # no return: NaN and inf travel as they are (assembly drops them)
    ranges[1::89] = np.inf
    return ScanLine(
        timestamp_s=t,
        angle_min_rad=-math.pi / 2,
        angle_increment_rad=math.pi / n,
        ranges_m=ranges,
        intensities=rng.uniform(0, 255, n).astype(np.float32) if intensities else None,
        time_increment_s=1 / 75_000,
    )


def raw_frame(frame_type: int, payload: bytes, *, sequence: int = 1, flags: int = 0) -> bytes:
    """A frame built by hand from the documented layout, independently of the encoder."""
    return struct.pack("<4sBBHQI", MAGIC, 1, frame_type, flags, sequence, len(payload)) + payload


def refusal(data: bytes, **limits: int) -> ProtocolError:
    with pytest.raises(ProtocolError) as info:
        decode_frame(data, **limits)
    return info.value


# --- layout ------------------------------------------------------------------------------------


def test_header_layout_matches_the_documented_offsets() -> None:
    data = encode_scan_line(0x0102030405060708, line(4, t=2.5, intensities=False))
    assert HEADER_SIZE == 20
    assert data[0:4] == b"TWSP"
    assert data[4] == 1  # version
    assert data[5] == FrameType.SCAN_LINE == 2
    assert struct.unpack_from("<H", data, 6)[0] == 0x2  # time_increment flag only
    assert struct.unpack_from("<Q", data, 8)[0] == 0x0102030405060708
    assert struct.unpack_from("<I", data, 16)[0] == len(data) - 20 == 36 + 4 * 4
    t, a0, da, dt, n = struct.unpack_from("<ddddI", data, 20)
    assert (t, a0, n) == (2.5, -math.pi / 2, 4)
    assert da == pytest.approx(math.pi / 4) and dt == pytest.approx(1 / 75_000)
    ranges = np.frombuffer(data, "<f4", count=4, offset=56)
    np.testing.assert_array_equal(ranges, line(4, intensities=False).ranges_m)


def test_hand_built_frames_decode() -> None:
    ranges = np.array([1.0, np.nan, 2.5], dtype="<f4")
    intens = np.array([7.0, 8.0, 9.0], dtype="<f4")
    payload = struct.pack("<ddddI", 5.0, 0.1, 0.2, 0.0, 3) + ranges.tobytes() + intens.tobytes()
    frame = decode_frame(raw_frame(2, payload, sequence=9, flags=0x1))
    assert isinstance(frame, ScanLineFrame) and frame.sequence == 9
    assert frame.line.time_increment_s is None  # flag 0x2 not set: the field is ignored
    np.testing.assert_array_equal(frame.line.ranges_m, ranges)
    assert frame.line.intensities is not None
    np.testing.assert_array_equal(frame.line.intensities, intens)

    odo = decode_frame(raw_frame(3, struct.pack("<dd4d", 1.5, 99.25, 1, 0, 0, 0), flags=0x1))
    assert odo == OdometryFrame(1, 1.5, 99.25, (1.0, 0.0, 0.0, 0.0))
    ack = decode_frame(raw_frame(16, struct.pack("<Q", 41), sequence=0))
    assert ack == AckFrame(41)
    err = decode_frame(raw_frame(17, struct.pack("<H", 11) + "zurück".encode(), sequence=0))
    assert err == ErrorFrame(ErrorCode.TIME_BACKWARDS, "zurück")


# --- round trips ---------------------------------------------------------------------------------


def test_every_frame_type_round_trips() -> None:
    h = header(direction=-1, source="test", sensor=SensorModel(rotation_hz=40.0))
    frame = decode_frame(encode_run_header(h))
    assert frame == RunHeaderFrame(0, h)
    assert decode_frame(encode_odometry(3, 1.0, -5.5)) == OdometryFrame(3, 1.0, -5.5, None)
    q = (math.cos(0.1), 0.0, math.sin(0.1), 0.0)
    assert decode_frame(encode_odometry(4, 1.0, 2.0, q)) == OdometryFrame(4, 1.0, 2.0, q)
    assert decode_frame(encode_end_of_run(77)) == EndOfRunFrame(77)
    assert decode_frame(encode_ack(2**64 - 1)) == AckFrame(2**64 - 1)
    assert decode_frame(encode_resume(0)) == ResumeFrame(0)
    err = decode_frame(encode_error(ErrorCode.SEQUENCE_GAP, "gap at #5", retryable=True))
    assert err == ErrorFrame(ErrorCode.SEQUENCE_GAP, "gap at #5", True)
    for f in (RunHeaderFrame(0, h), OdometryFrame(5, 2.0, 3.0, q), AckFrame(9), err):
        assert decode_frame(encode_frame(f)) == f


@settings(max_examples=60, deadline=None)
@given(
    n=st.integers(0, 400),
    seed=st.integers(0, 2**32 - 1),
    with_intensities=st.booleans(),
    time_increment=st.one_of(st.none(), st.floats(0.0, 1e-3)),
    sequence=st.integers(1, 2**64 - 1),
)
def test_scan_lines_round_trip_bit_exactly(
    n: int, seed: int, with_intensities: bool, time_increment: float | None, sequence: int
) -> None:
    rng = np.random.default_rng(seed)
    ranges = rng.uniform(-1, 100, n).astype(np.float32)
    ranges[rng.random(n) < 0.1] = np.nan
    original = ScanLine(
        timestamp_s=float(rng.uniform(0, 2e9)),
        angle_min_rad=float(rng.uniform(-4, 4)),
        angle_increment_rad=float(rng.uniform(1e-4, 0.1)) * (1 if seed % 2 else -1),
        ranges_m=ranges,
        intensities=rng.random(n).astype(np.float32) if with_intensities else None,
        time_increment_s=time_increment,
    )
    frame = decode_frame(encode_scan_line(sequence, original))
    assert isinstance(frame, ScanLineFrame) and frame.sequence == sequence
    got = frame.line
    assert got.timestamp_s == original.timestamp_s
    assert got.angle_min_rad == original.angle_min_rad
    assert got.angle_increment_rad == original.angle_increment_rad
    assert got.time_increment_s == original.time_increment_s
    assert got.ranges_m.dtype == np.float32 and got.ranges_m.flags.writeable
    np.testing.assert_array_equal(got.ranges_m, original.ranges_m)
    if with_intensities:
        assert got.intensities is not None
        np.testing.assert_array_equal(got.intensities, original.intensities)
    else:
        assert got.intensities is None


def test_a_3750_beam_line_encodes_and_decodes_fast() -> None:
    scan = line(3750)
    data = encode_scan_line(1, scan)
    assert len(data) == 20 + 36 + 2 * 4 * 3750
    repeats = 300
    start = time.perf_counter()
    for k in range(repeats):
        decode_frame(encode_scan_line(k + 1, scan))
    per_round_trip_s = (time.perf_counter() - start) / repeats
    # Measured about 10 us here; a per-beam Python loop would take milliseconds.
    assert per_round_trip_s < 300e-6, f"{per_round_trip_s * 1e6:.0f} us per 3750-beam round trip"


# --- refusals ----------------------------------------------------------------------------------


def test_every_truncation_is_refused_as_truncated() -> None:
    data = encode_scan_line(5, line(50))
    for cut in range(len(data)):
        err = refusal(data[:cut])
        assert err.code == ErrorCode.TRUNCATED, (cut, err)


def test_header_field_refusals_name_the_problem() -> None:
    good = encode_odometry(1, 1.0, 2.0)
    err = refusal(b"XXXX" + good[4:])
    assert err.code == ErrorCode.BAD_MAGIC and "XXXX" in err.message
    err = refusal(good[:4] + bytes([2]) + good[5:])
    assert err.code == ErrorCode.UNKNOWN_VERSION and "version 2" in err.message
    err = refusal(good[:5] + bytes([9]) + good[6:])
    assert err.code == ErrorCode.UNKNOWN_TYPE and "9" in err.message
    err = refusal(good + b"\x00")
    assert err.code == ErrorCode.LENGTH_MISMATCH and "after its payload" in err.message
    err = refusal(good[:6] + struct.pack("<H", 0x4) + good[8:])
    assert err.code == ErrorCode.BAD_FLAGS
    assert str(err).startswith("BAD_FLAGS: ")


def test_absurd_sizes_are_refused_before_reading() -> None:
    # A header declaring 4 GiB of payload is refused on its own: nothing else need arrive.
    err = refusal(raw_frame(2, b"")[:16] + struct.pack("<I", 2**32 - 1))
    assert err.code == ErrorCode.TOO_LARGE and "4294967295" in err.message
    err = refusal(encode_scan_line(1, line(300)), max_payload_bytes=1000)
    assert err.code == ErrorCode.TOO_LARGE
    err = refusal(encode_scan_line(1, line(300)), max_beams=299)
    assert err.code == ErrorCode.TOO_LARGE and "300 beams" in err.message
    # The beam count itself is checked against the limit, not trusted to size an array.
    huge_n = struct.pack("<ddddI", 1.0, 0.0, 0.01, 0.0, 2**32 - 1)
    err = refusal(raw_frame(2, huge_n))
    assert err.code == ErrorCode.TOO_LARGE and str(2**32 - 1) in err.message
    with pytest.raises(ProtocolError, match="exceed the limit"):
        encode_scan_line(1, line(DEFAULT_MAX_BEAMS + 1, intensities=False))


def test_payload_lengths_must_match_the_content() -> None:
    fixed = struct.pack("<ddddI", 1.0, 0.0, 0.01, 0.0, 10)
    err = refusal(raw_frame(2, fixed + bytes(4 * 9)))  # 9 ranges for n = 10
    assert err.code == ErrorCode.LENGTH_MISMATCH and "expected 76" in err.message
    err = refusal(raw_frame(2, fixed + bytes(4 * 10), flags=0x1))  # intensities flagged, absent
    assert err.code == ErrorCode.LENGTH_MISMATCH
    err = refusal(raw_frame(3, struct.pack("<dd", 1.0, 2.0), flags=0x1))  # attitude flagged
    assert err.code == ErrorCode.LENGTH_MISMATCH
    assert refusal(raw_frame(4, b"\x00")).code == ErrorCode.LENGTH_MISMATCH
    assert refusal(raw_frame(16, b"\x00" * 4, sequence=0)).code == ErrorCode.LENGTH_MISMATCH


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_times_and_positions_are_refused(bad: float) -> None:
    scan = struct.pack("<ddddI", bad, 0.0, 0.01, 0.0, 1) + bytes(4)
    err = refusal(raw_frame(2, scan, sequence=12))
    assert err.code == ErrorCode.BAD_VALUE and "timestamp_s" in err.message and "#12" in err.message
    err = refusal(raw_frame(2, struct.pack("<ddddI", 1.0, bad, 0.01, 0.0, 1) + bytes(4)))
    assert err.code == ErrorCode.BAD_VALUE and "angle_min_rad" in err.message
    err = refusal(raw_frame(3, struct.pack("<dd", bad, 0.0)))
    assert err.code == ErrorCode.BAD_VALUE and "timestamp_s" in err.message
    err = refusal(raw_frame(3, struct.pack("<dd", 1.0, bad)))
    assert err.code == ErrorCode.BAD_VALUE and "chainage_m" in err.message
    with pytest.raises(ProtocolError, match="timestamp_s"):
        encode_odometry(1, bad, 0.0)


def test_bad_values_in_scan_and_odometry_frames_are_refused() -> None:
    zero_step = struct.pack("<ddddI", 1.0, 0.0, 0.0, 0.0, 2) + bytes(8)
    assert "angle_increment_rad is 0" in refusal(raw_frame(2, zero_step)).message
    negative_dt = struct.pack("<ddddI", 1.0, 0.0, 0.1, -1e-5, 1) + bytes(4)
    assert "negative" in refusal(raw_frame(2, negative_dt, flags=0x2)).message
    not_unit = struct.pack("<dd4d", 1.0, 2.0, 0.5, 0.0, 0.0, 0.0)
    err = refusal(raw_frame(3, not_unit, flags=0x1))
    assert err.code == ErrorCode.BAD_VALUE and "norm 0.5" in err.message
    with pytest.raises(ProtocolError, match="1-D"):
        encode_scan_line(1, ScanLine(0.0, 0.0, 0.1, np.zeros((2, 2), np.float32)))
    mismatched = ScanLine(0.0, 0.0, 0.1, np.zeros(3, np.float32), np.zeros(2, np.float32))
    with pytest.raises(ProtocolError, match="intensities shape"):
        encode_scan_line(1, mismatched)
    with pytest.raises(ProtocolError, match="sequence -1"):
        encode_end_of_run(-1)


def test_run_header_refusals_name_the_field() -> None:
    document = json.loads(header().model_dump_json())

    def with_payload(doc: object) -> ProtocolError:
        return refusal(raw_frame(1, json.dumps(doc).encode(), sequence=0))

    err = refusal(raw_frame(1, b"{not json", sequence=0))
    assert err.code == ErrorCode.BAD_HEADER and "not UTF-8 JSON" in err.message
    err = with_payload({**document, "direction": 0})
    assert err.code == ErrorCode.BAD_HEADER and "direction" in err.message
    err = with_payload({**document, "run_id": "../etc"})
    assert "run_id" in err.message
    err = with_payload({**document, "sensor": {"min_range_m": 5.0, "max_range_m": 1.0}})
    assert "min_range_m 5.0 must be below" in err.message
    skewed = [[1, 0.2, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]
    err = with_payload({**document, "T_body_sensor": skewed})
    assert "T_body_sensor" in err.message and "rotation" in err.message
    err = with_payload({k: v for k, v in document.items() if k != "tube_id"})
    assert "tube_id" in err.message
    err = with_payload({**document, "colour": "red"})
    assert "colour" in err.message  # version 1 is frozen: unknown keys are refused
    err = refusal(raw_frame(1, json.dumps(document).encode(), sequence=3))
    assert err.code == ErrorCode.BAD_VALUE and "sequence 0" in err.message
    err = with_payload({**document, "start_chainage_m": "NaN"})
    assert "start_chainage_m" in err.message


def test_run_header_gives_the_assembly_parameters() -> None:
    T = np.eye(4)
    T[:3, 3] = (0.1, 0.0, 0.35)
    h = header(
        T_body_sensor=T.tolist(), sensor=SensorModel(pulse_rate_hz=50_000.0, max_range_m=8.0)
    )
    params = h.assemble_params()
    np.testing.assert_array_equal(params.mount.as_matrix(), T)
    assert (params.pulse_rate_hz, params.max_range_m, params.min_range_m) == (50_000.0, 8.0, 0.05)


# --- stream rules ------------------------------------------------------------------------------


def scan_frame(sequence: int, t: float) -> ScanLineFrame:
    return ScanLineFrame(sequence, line(3, t=t, intensities=False))


def test_validator_accepts_a_well_formed_stream() -> None:
    v = StreamValidator()
    frames = [
        RunHeaderFrame(0, header()),
        OdometryFrame(1, 0.0, 0.0),
        scan_frame(2, 0.0),
        scan_frame(3, 0.0),  # equal scan times are allowed
        OdometryFrame(4, 0.01, 0.003),
        EndOfRunFrame(5),
    ]
    assert all(v.check(f) for f in frames)
    assert v.state == StreamState(6, 0.0, 0.01, True)


def test_duplicates_are_ignored_and_gaps_refused() -> None:
    v = StreamValidator()
    assert v.check(RunHeaderFrame(0, header()))
    assert v.check(OdometryFrame(1, 0.0, 0.0))
    assert v.check(scan_frame(2, 1.0))
    assert not v.check(OdometryFrame(1, 0.0, 0.0))  # a resend after resume: ignored
    assert not v.check(scan_frame(2, 1.0))
    assert v.state.next_sequence == 3
    with pytest.raises(ProtocolError) as info:
        v.check(scan_frame(5, 2.0))
    assert info.value.code == ErrorCode.SEQUENCE_GAP and "expected #3" in info.value.message


def test_time_going_backwards_is_refused_per_stream() -> None:
    v = StreamValidator()
    v.check(RunHeaderFrame(0, header()))
    v.check(scan_frame(1, 5.0))
    assert v.check(OdometryFrame(2, 1.0, 0.0))  # odometry has its own clock
    with pytest.raises(ProtocolError) as info:
        v.check(scan_frame(3, 4.999))
    assert info.value.code == ErrorCode.TIME_BACKWARDS and "goes backwards at #3" in str(info.value)
    assert v.state.next_sequence == 3  # the refused frame changed nothing
    with pytest.raises(ProtocolError, match="does not advance at #3"):
        v.check(OdometryFrame(3, 1.0, 0.1))


def test_order_and_role_rules() -> None:
    v = StreamValidator()
    with pytest.raises(ProtocolError) as info:
        v.check(scan_frame(1, 0.0))
    assert info.value.code == ErrorCode.OUT_OF_ORDER and "before the RUN_HEADER" in str(info.value)
    for server_frame in (AckFrame(1), ResumeFrame(0), ErrorFrame(ErrorCode.TRUNCATED, "x")):
        with pytest.raises(ProtocolError) as info:
            v.check(server_frame)
        assert info.value.code == ErrorCode.WRONG_ROLE
    v.check(RunHeaderFrame(0, header()))
    with pytest.raises(ProtocolError, match="second RUN_HEADER"):
        v.check(RunHeaderFrame(0, header()))
    v.check(EndOfRunFrame(1))
    with pytest.raises(ProtocolError, match="after END_OF_RUN"):
        v.check(scan_frame(2, 0.0))


def test_a_resumed_connection_continues_the_stream() -> None:
    first = StreamValidator()
    first.check(RunHeaderFrame(0, header()))
    first.check(scan_frame(1, 3.0))
    second = StreamValidator(first.state)
    with pytest.raises(ProtocolError, match="before the RUN_HEADER"):
        second.check(scan_frame(2, 3.5))
    second.check(RunHeaderFrame(0, header()))
    assert not second.check(scan_frame(1, 3.0))
    with pytest.raises(ProtocolError, match="backwards"):
        second.check(scan_frame(2, 2.0))  # time is remembered across connections
    assert second.check(scan_frame(2, 3.5))
