"""tubewatch.scan.assemble: scan lines + odometry -> cloud, and the streaming variant."""

from __future__ import annotations

import logging
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tubewatch.scan.assemble import (
    AssembleParams,
    MountParams,
    StreamAssembler,
    assemble,
    assemble_with_stats,
    rotate_wxyz,
    rpy_to_matrix,
    slerp_wxyz,
)
from tubewatch.scan.types import Odometry, PointCloud, ScanLine
from tubewatch.simulate import MoverParams, SceneParams, SensorParams, simulate_run

DT = 1.0 / 75_000


def line(
    t0: float, ranges: list[float], a0: float = 0.0, da: float = math.pi / 4, **kw
) -> ScanLine:
    return ScanLine(t0, a0, da, np.asarray(ranges, dtype=np.float32), time_increment_s=DT, **kw)


def still(chainage_m: float, t0: float = -1.0, t1: float = 1.0) -> Odometry:
    return Odometry(np.array([t0, t1]), np.array([chainage_m, chainage_m]))


def test_single_line_lies_in_the_y_z_plane_at_the_chainage() -> None:
    angles = np.arange(5) * math.pi / 4  # +y, between, +z, between, -y
    cloud = assemble([line(0.0, [1.0, 2.0, 1.5, 2.0, 1.0])], still(5.3))
    assert cloud.origin.tolist() == [5.0, 0.0, 0.0]  # first chainage rounded down to the metre
    r = np.array([1.0, 2.0, 1.5, 2.0, 1.0])
    expected = np.stack([np.full(5, 0.3), r * np.cos(angles), r * np.sin(angles)], axis=1)
    np.testing.assert_allclose(cloud.points, expected, atol=1e-6)
    assert cloud.points.dtype == np.float32
    assert cloud.fields["timestamp_s"].dtype == np.float64
    np.testing.assert_allclose(cloud.fields["timestamp_s"], np.arange(5) * DT)
    assert cloud.fields["line"].dtype == np.int32
    assert "intensity" not in cloud.fields


def test_inverted_mast_mount_maps_sensor_axes_into_the_body() -> None:
    # Sensor 1.5 m up, rolled 180 deg: its +z looks down, its +y points to the body's -y.
    params = AssembleParams(mount=MountParams(translation_m=(0.1, 0.0, 1.5), rpy_deg=(180, 0, 0)))
    cloud = assemble([line(0.0, [1.0, 1.5])], still(0.0), params, chainage_origin_m=0.0)
    np.testing.assert_allclose(cloud.points[0], [0.1, -1.0, 1.5], atol=1e-6)
    c = 1.5 * math.cos(math.pi / 4)
    np.testing.assert_allclose(cloud.points[1], [0.1, -c, 1.5 - c], atol=1e-6)


def test_mount_matrix_gives_the_same_as_translation_and_rpy() -> None:
    rpy = MountParams(translation_m=(0.2, -0.1, 1.2), rpy_deg=(170.0, 3.0, -2.0))
    T = rpy.as_matrix()
    as_matrix = MountParams(matrix=tuple(tuple(float(v) for v in row) for row in T))  # type: ignore[arg-type]
    lines = [line(0.0, [1.0, 2.0, 3.0, 2.5])]
    a = assemble(lines, still(0.0), AssembleParams(mount=rpy))
    b = assemble(lines, still(0.0), AssembleParams(mount=as_matrix))
    np.testing.assert_allclose(a.points, b.points, atol=1e-6)
    np.testing.assert_allclose(T[:3, :3], rpy_to_matrix(*np.radians((170.0, 3.0, -2.0))))


def test_mount_matrix_that_is_not_rigid_is_refused() -> None:
    bad = ((2.0, 0, 0, 0), (0, 1.0, 0, 0), (0, 0, 1.0, 0), (0, 0, 0, 1.0))
    with pytest.raises(ValueError, match="not proper"):
        MountParams(matrix=bad)
    with pytest.raises(ValueError, match="last row"):
        MountParams(matrix=((1.0, 0, 0, 0), (0, 1.0, 0, 0), (0, 0, 1.0, 0), (0, 0, 1.0, 1.0)))


def test_nan_inf_and_out_of_range_returns_are_dropped_and_counted(
    caplog: pytest.LogCaptureFixture,
) -> None:
    ranges = [0.01, 0.5, math.nan, math.inf, 11.0, 5.0, -1.0, 10.0]
    caplog.set_level(logging.INFO, logger="tubewatch.scan.assemble")
    result = assemble_with_stats([line(0.0, ranges, da=0.1)], still(0.0))
    r = np.linalg.norm(result.cloud.points[:, 1:], axis=1)
    np.testing.assert_allclose(r, [0.5, 5.0, 10.0], rtol=1e-6)
    s = result.stats
    assert (s.n_beams, s.n_points, s.n_nonfinite, s.n_out_of_range, s.n_outside_odometry) == (
        8, 3, 2, 3, 0,
    )  # fmt: skip
    assert "8 beams -> 3 points" in caplog.text
    narrow = AssembleParams(min_range_m=1.0, max_range_m=6.0)
    assert len(assemble([line(0.0, ranges, da=0.1)], still(0.0), narrow)) == 1


def test_beams_outside_the_odometry_span_are_dropped_not_extrapolated(
    caplog: pytest.LogCaptureFixture,
) -> None:
    # 100 beams over 1.32 ms; the odometry ends after beam 49 and starts with beam 10.
    odo = Odometry(np.array([10 * DT, 49.5 * DT]), np.array([1.0, 2.0]))
    result = assemble_with_stats([line(0.0, [1.0] * 100, da=0.01)], odo)
    assert result.stats.n_points == 40
    assert result.stats.n_outside_odometry == 60
    x = result.cloud.absolute()[:, 0]
    assert x.min() >= 1.0 and x.max() <= 2.0
    assert "dropped 60 of 100 beams outside the odometry" in caplog.text


def test_deskew_places_each_beam_at_its_own_time() -> None:
    v = 1.7
    ts = np.arange(0.0, 0.2, 0.01)
    odo = Odometry(ts, v * ts)
    scan = ScanLine(0.05, 0.0, 0.01, np.ones(1000, np.float32), time_increment_s=DT)
    deskewed = assemble([scan], odo, chainage_origin_m=0.0)
    t_beam = 0.05 + np.arange(1000) * DT
    np.testing.assert_allclose(deskewed.points[:, 0], v * t_beam, atol=1e-6)
    skewed = assemble([scan], odo, AssembleParams(deskew=False), chainage_origin_m=0.0)
    np.testing.assert_allclose(skewed.points[:, 0], v * 0.05, atol=1e-6)
    # The beam's own time stays in the field either way.
    np.testing.assert_allclose(skewed.fields["timestamp_s"], t_beam)


def test_time_increment_none_uses_the_pulse_rate() -> None:
    ts = np.array([0.0, 1.0])
    scan = ScanLine(0.0, 0.0, 0.01, np.ones(11, np.float32))
    cloud = assemble([scan], Odometry(ts, ts), AssembleParams(pulse_rate_hz=1000.0))
    np.testing.assert_allclose(cloud.points[:, 0], np.arange(11) * 1e-3, atol=1e-6)


def test_attitude_is_slerped_at_the_beam_time() -> None:
    # Body rolls about x from 0 to 20 degrees in one second; a beam at 0.25 s sees 5 degrees.
    q_end = [math.cos(math.radians(10)), math.sin(math.radians(10)), 0.0, 0.0]
    odo = Odometry(np.array([0.0, 1.0]), np.array([0.0, 0.0]), np.array([[1.0, 0, 0, 0], q_end]))
    scan = ScanLine(0.25, math.pi / 2, 0.0, np.array([2.0], np.float32), time_increment_s=0.0)
    p = assemble([scan], odo, chainage_origin_m=0.0).points[0]
    expected = rpy_to_matrix(math.radians(5.0), 0.0, 0.0) @ [0.0, 0.0, 2.0]
    np.testing.assert_allclose(p, expected, atol=1e-6)


unit_quaternions = st.lists(st.floats(-1.0, 1.0, allow_nan=False), min_size=4, max_size=4).filter(
    lambda q: np.linalg.norm(q) > 0.1
)


@settings(max_examples=60, deadline=None)
@given(unit_quaternions, unit_quaternions, st.floats(0.0, 1.0))
def test_slerp_is_a_constant_speed_unit_path(a: list[float], b: list[float], w: float) -> None:
    q0 = np.asarray(a) / np.linalg.norm(a)
    q1 = np.asarray(b) / np.linalg.norm(b)
    qs = slerp_wxyz(np.array([q0, q0, q0]), np.array([q1, q1, q1]), np.array([0.0, w, 1.0]))
    np.testing.assert_allclose(np.linalg.norm(qs, axis=1), 1.0, atol=1e-9)
    assert abs(abs(qs[0] @ q0) - 1.0) < 1e-9
    assert abs(abs(qs[2] @ q1) - 1.0) < 1e-9

    def angle(p: np.ndarray, q: np.ndarray) -> float:
        return 2.0 * math.acos(min(1.0, abs(float(p @ q))))

    total = angle(q0, q1)
    assert angle(q0, qs[1]) == pytest.approx(w * total, abs=1e-6)


@settings(max_examples=40, deadline=None)
@given(
    st.tuples(*[st.floats(-180.0, 180.0)] * 3),
    st.tuples(*[st.floats(-2.0, 2.0)] * 3),
    st.floats(0.1, 9.0),
    st.floats(-math.pi, math.pi),
)
def test_a_point_lies_at_its_range_from_the_sensor(
    rpy: tuple[float, float, float], xyz: tuple[float, float, float], r: float, angle: float
) -> None:
    mount = MountParams(translation_m=xyz, rpy_deg=rpy)
    scan = ScanLine(0.0, angle, 0.0, np.array([r], np.float32), time_increment_s=0.0)
    cloud = assemble([scan], still(2.0), AssembleParams(mount=mount), chainage_origin_m=0.0)
    sensor_at = np.array([2.0, 0.0, 0.0]) + np.asarray(xyz)
    assert np.linalg.norm(cloud.points[0] - sensor_at) == pytest.approx(r, abs=2e-5)


def test_rotate_matches_the_rotation_matrix() -> None:
    rng = np.random.default_rng(3)
    roll, pitch, yaw = rng.uniform(-math.pi, math.pi, 3)
    cr, sr, cp, sp, cy, sy = (f(a / 2) for a in (roll, pitch, yaw) for f in (math.cos, math.sin))
    q = np.array(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ]
    )
    v = rng.normal(size=(5, 3))
    out = rotate_wxyz(np.tile(q, (5, 1)), v)
    np.testing.assert_allclose(out, v @ rpy_to_matrix(roll, pitch, yaw).T, atol=1e-12)


def test_far_chainage_keeps_millimetres() -> None:
    base = 12_345.678
    cloud = assemble([line(0.0, [1.0])], still(base))
    assert cloud.origin[0] == 12_345.0
    assert cloud.points[0, 0] == pytest.approx(0.678, abs=1e-6)
    np.testing.assert_allclose(cloud.absolute()[0, 0], base, atol=1e-6)


def test_intensity_only_when_every_line_has_it() -> None:
    with_i = line(0.0, [1.0, 2.0], intensities=np.array([0.2, 0.4], np.float32))
    cloud = assemble([with_i, line(0.01, [1.0, 2.0], intensities=np.ones(2, np.float32))], still(0))
    np.testing.assert_allclose(cloud.fields["intensity"], [0.2, 0.4, 1.0, 1.0])
    np.testing.assert_array_equal(cloud.fields["line"], [0, 0, 1, 1])
    assert "intensity" not in assemble([with_i, line(0.01, [1.0])], still(0)).fields


def test_bad_input_names_the_problem() -> None:
    with pytest.raises(ValueError, match="sample 2 .* is not after sample 1"):
        assemble([], Odometry(np.array([0.0, 1.0, 1.0]), np.zeros(3)))
    with pytest.raises(ValueError, match="attitude_wxyz must have shape"):
        assemble([], Odometry(np.array([0.0, 1.0]), np.zeros(2), np.ones((2, 3))))
    with pytest.raises(ValueError, match="NaN"):
        assemble([], Odometry(np.array([0.0, np.nan]), np.zeros(2)))
    with pytest.raises(ValueError, match="non-empty"):
        assemble([], Odometry(np.array([]), np.array([])))
    with pytest.raises(ValueError, match="3 intensities for 2 ranges"):
        assemble([line(0.0, [1.0, 2.0], intensities=np.ones(3, np.float32))], still(0))
    with pytest.raises(ValueError, match="must be below max_range_m"):
        AssembleParams(min_range_m=5.0, max_range_m=1.0)


def test_empty_input_gives_an_empty_cloud() -> None:
    cloud = assemble([], still(3.0))
    assert len(cloud) == 0 and cloud.points.shape == (0, 3)


# --- streaming ----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def rocking_run():  # type: ignore[no-untyped-def]
    """A short simulated run with a rocking mover and an IMU, so the slerp path is used too."""
    mover = MoverParams(
        speed_mps=1.0, end_m=1.5, attitude_wobble_deg=1.0, imu=True, start_time_s=1.7e9
    )
    return simulate_run(SceneParams(length_m=3.0), SensorParams(), mover, seed=5)


def _arrivals(run) -> list[tuple[float, str, object]]:  # type: ignore[no-untyped-def]
    """Odometry samples and lines in the order a live mover would send them."""
    events: list[tuple[float, str, object]] = []
    odo = run.odometry
    for i, t in enumerate(odo.timestamps_s):
        events.append((float(t), "odometry", i))
    for scan in run.lines:
        # A line is sent when its last beam has been measured.
        events.append((scan.timestamp_s + len(scan.ranges_m) * DT, "line", scan))
    events.sort(key=lambda e: (e[0], e[1]))
    return events


def test_streaming_in_chunks_gives_the_same_points_as_one_go(rocking_run) -> None:  # type: ignore[no-untyped-def]
    params = rocking_run.sensor.assemble_params()
    batch = assemble(rocking_run.lines, rocking_run.odometry, params)
    stream = StreamAssembler(params)
    odo = rocking_run.odometry
    rng = np.random.default_rng(0)
    pieces: list[PointCloud] = []
    for k, (_, kind, item) in enumerate(_arrivals(rocking_run)):
        if kind == "odometry":
            i = int(item)  # type: ignore[call-overload]
            stream.add_odometry(odo.timestamps_s[i], odo.chainage_m[i], odo.attitude_wxyz[i])
        else:
            stream.add_scan_line(item)  # type: ignore[arg-type]
        if rng.random() < 0.05 or k % 97 == 0:
            pieces.append(stream.drain())
    pieces.append(stream.drain(final=True))
    assert stream.pending_lines == 0
    pieces = [p for p in pieces if len(p)]  # an empty drain carries no fields
    assert len(pieces) > 5  # it really came in chunks
    points = np.concatenate([p.points for p in pieces])
    assert points.shape == batch.points.shape
    np.testing.assert_allclose(points, batch.points, atol=1e-5)
    for name in ("line", "timestamp_s", "intensity"):
        np.testing.assert_array_equal(
            np.concatenate([p.fields[name] for p in pieces]), batch.fields[name]
        )
    assert all(np.array_equal(p.origin, batch.origin) for p in pieces)
    assert stream.stats.n_points == len(batch)


def test_stream_keeps_uncovered_lines_pending() -> None:
    stream = StreamAssembler(chainage_origin_m=0.0)
    stream.add_scan_line(line(0.5, [1.0, 1.0]))
    stream.add_odometry(0.0, 0.0)
    assert len(stream.drain()) == 0 and stream.pending_lines == 1
    stream.add_odometry(0.5, 0.5)  # covers the first beam only
    assert len(stream.drain()) == 0 and stream.pending_lines == 1
    stream.add_odometry(1.0, 1.0)
    cloud = stream.drain()
    assert len(cloud) == 2 and stream.pending_lines == 0
    np.testing.assert_allclose(cloud.points[:, 0], [0.5, 0.5 + DT], atol=1e-6)


def test_stream_refuses_time_going_backwards() -> None:
    stream = StreamAssembler()
    stream.add_odometry(1.0, 0.0)
    with pytest.raises(ValueError, match="odometry time goes backwards"):
        stream.add_odometry(0.9, 0.1)
    with pytest.raises(ValueError, match="odometry time goes backwards"):
        stream.add_odometry(1.0, 0.1)
    stream.add_scan_line(line(2.0, [1.0]))
    with pytest.raises(ValueError, match="scan line time goes backwards"):
        stream.add_scan_line(line(1.5, [1.0]))
    with pytest.raises(ValueError, match="every sample or with none"):
        stream.add_odometry(2.0, 0.2, [1.0, 0.0, 0.0, 0.0])


def test_stream_final_drain_drops_what_odometry_never_covered() -> None:
    stream = StreamAssembler()
    stream.add_odometry(0.0, 3.4)
    stream.add_odometry(1.0, 3.4)
    stream.add_scan_line(line(0.999, [1.0] * 100))  # beams run past t = 1.0
    assert len(stream.drain()) == 0
    cloud = stream.drain(final=True)
    assert 0 < len(cloud) < 100
    assert stream.stats.n_outside_odometry == 100 - len(cloud)
    assert cloud.origin[0] == 3.0


def test_stream_without_any_odometry_counts_its_lines_as_lost() -> None:
    stream = StreamAssembler()
    stream.add_scan_line(line(0.0, [1.0, math.nan, 2.0]))
    assert len(stream.drain()) == 0 and stream.pending_lines == 1
    assert len(stream.drain(final=True)) == 0 and stream.pending_lines == 0
    assert (stream.stats.n_beams, stream.stats.n_outside_odometry, stream.stats.n_nonfinite) == (
        3,
        2,
        1,
    )


def test_stream_forgets_odometry_no_line_can_need() -> None:
    stream = StreamAssembler()
    for k in range(2000):
        t = k * 0.01
        stream.add_odometry(t, 0.3 * t)
        if k % 5 == 4:
            stream.add_scan_line(line(t - 0.04, [1.0, 1.0]))
            stream.drain()
    assert stream.stats.n_points == 2 * 400
    assert len(stream._ts) < 10  # bounded memory for a live run
