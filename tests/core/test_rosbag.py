"""ROS bags: what is written replays to the same scan lines, odometry, mount and cloud."""

from __future__ import annotations

import math
from collections.abc import Collection
from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import Writer
from rosbags.typesys import Stores, get_typestore
from scipy.spatial.transform import Rotation

from tubewatch.io.rosbag import (
    M_LASER_SENSOR,
    BagLayout,
    RosbagError,
    read_rosbag,
    write_rosbag_ros1,
    write_rosbag_ros2,
)
from tubewatch.scan.assemble import AssembleParams, MountParams, assemble
from tubewatch.scan.types import Odometry, ScanLine

T0 = 1.7e9  # Unix-like stamps: float64 keeps about 0.2 us at this size


def mount() -> NDArray[np.float64]:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", [180.0, 2.0, -1.5], degrees=True).as_matrix()
    T[:3, 3] = (0.12, -0.03, 1.5)
    return T


def numpy_run(n_lines: int = 30, beams: int = 900, attitude: bool = True) -> tuple:
    rng = np.random.default_rng(7)
    lines = []
    for k in range(n_lines):
        ranges = rng.uniform(0.5, 3.0, beams).astype(np.float32)
        ranges[rng.random(beams) < 0.05] = np.nan
        ranges[rng.random(beams) < 0.02] = np.inf
        lines.append(
            ScanLine(
                T0 + k / 20.0,
                -math.pi / 2,
                math.pi / (beams - 1),
                ranges,
                rng.uniform(0, 1, beams).astype(np.float32) if k % 2 == 0 else None,
                1 / 18_000 if k % 3 else None,
            )
        )
    t = T0 - 0.02 + np.arange(0, n_lines / 20.0 + 0.1, 0.01)
    q = None
    if attitude:
        rpy = np.column_stack([0.01 * np.sin(t - T0), 0.005 * np.cos(t - T0), 0 * t])
        xyzw = Rotation.from_euler("xyz", rpy).as_quat()
        q = xyzw[:, [3, 0, 1, 2]]
    return lines, Odometry(t, 250.0 + 0.8 * (t - T0), q)


def assert_same_lines(got: list[ScanLine], want: list[ScanLine]) -> None:
    assert len(got) == len(want)
    for g, w in zip(got, want, strict=True):
        assert abs(g.timestamp_s - w.timestamp_s) < 1e-6
        # LaserScan carries angles and time_increment as float32.
        assert g.angle_min_rad == pytest.approx(w.angle_min_rad, abs=1e-7)
        assert g.angle_increment_rad == pytest.approx(w.angle_increment_rad, rel=1e-6)
        if w.time_increment_s is None:
            assert g.time_increment_s is None
        else:
            assert g.time_increment_s == pytest.approx(w.time_increment_s, rel=1e-6)
        np.testing.assert_array_equal(g.ranges_m, w.ranges_m)  # NaN and inf included
        if w.intensities is None:
            assert g.intensities is None
        else:
            np.testing.assert_array_equal(g.intensities, w.intensities)


def assert_same_odometry(got: Odometry, want: Odometry) -> None:
    np.testing.assert_allclose(got.timestamps_s, want.timestamps_s, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(got.chainage_m, want.chainage_m)
    if want.attitude_wxyz is None:
        # A level mover is written as identity orientations and reads back as such.
        assert got.attitude_wxyz is not None
        np.testing.assert_allclose(got.attitude_wxyz, [[1.0, 0, 0, 0]] * len(want.timestamps_s))
    else:
        assert got.attitude_wxyz is not None
        np.testing.assert_allclose(got.attitude_wxyz, want.attitude_wxyz, atol=1e-12)


@pytest.mark.parametrize("kind", ["sqlite3", "mcap", "mcap-file", "ros1"])
def test_a_written_bag_replays_to_the_same_run(tmp_path: Path, kind: str) -> None:
    lines, odometry = numpy_run()
    T = mount()
    # Receive times lag the stamps as over a wireless link: the reader must use the stamps.
    layout = BagLayout(T_body_sensor=T, receive_delay_s=0.07, max_range_m=8.0)
    if kind == "ros1":
        path = write_rosbag_ros1(tmp_path / "run.bag", lines, odometry, layout)
    else:
        storage = "sqlite3" if kind == "sqlite3" else "mcap"
        path = write_rosbag_ros2(tmp_path / "run", lines, odometry, layout, storage=storage)
        if kind == "mcap-file":
            (path,) = path.glob("*.mcap")  # the storage file alone, without metadata.yaml
    run = read_rosbag(path)
    assert_same_lines(run.lines, lines)
    assert_same_odometry(run.odometry, odometry)
    assert run.T_body_sensor is not None
    np.testing.assert_allclose(run.T_body_sensor, T, atol=1e-9)
    assert (run.scan_topic, run.odom_topic) == ("/scan", "/odom")
    assert (run.laser_frame_id, run.base_frame_id) == ("laser", "base_link")
    assert run.min_range_m == pytest.approx(0.05) and run.max_range_m == 8.0
    assert run.duplicate_odometry_stamps == 0


def test_replayed_bag_assembles_to_the_same_cloud(tmp_path: Path) -> None:
    lines, odometry = numpy_run(n_lines=40)
    T = mount()
    path = write_rosbag_ros2(
        tmp_path / "run", lines, odometry, BagLayout(T_body_sensor=T), storage="mcap"
    )
    run = read_rosbag(path)
    assert run.T_body_sensor is not None
    direct_params = AssembleParams(mount=MountParams(matrix=T.tolist()), pulse_rate_hz=18_000)
    bag_params = AssembleParams(
        mount=MountParams(matrix=run.T_body_sensor.tolist()), pulse_rate_hz=18_000
    )
    direct = assemble(lines, odometry, direct_params, chainage_origin_m=250.0)
    replayed = assemble(run.lines, run.odometry, bag_params, chainage_origin_m=250.0)
    assert len(replayed) == len(direct) > 20_000
    # Angles went through float32: 1e-7 rad at 3 m is 0.3 um.
    assert np.abs(replayed.points - direct.points).max() < 1e-5
    np.testing.assert_array_equal(replayed.fields["line"], direct.fields["line"])


def test_a_simulated_run_replays_through_a_bag_to_the_same_cloud(tmp_path: Path) -> None:
    from tubewatch.simulate import MoverParams, SceneParams, SensorParams, simulate_run

    sensor = SensorParams()
    sim = simulate_run(
        SceneParams(length_m=1.5), sensor, MoverParams(speed_mps=1.7, start_time_s=T0), seed=3
    )
    T = sensor.mount.as_matrix()
    path = write_rosbag_ros1(
        tmp_path / "sim.bag", sim.lines, sim.odometry, BagLayout(T_body_sensor=T)
    )
    run = read_rosbag(path)
    assert_same_lines(run.lines, sim.lines)
    assert run.T_body_sensor is not None
    np.testing.assert_allclose(run.T_body_sensor, T, atol=1e-9)
    direct = assemble(sim.lines, sim.odometry, sensor.assemble_params(), chainage_origin_m=0.0)
    params = AssembleParams(mount=MountParams(matrix=run.T_body_sensor.tolist()))
    replayed = assemble(run.lines, run.odometry, params, chainage_origin_m=0.0)
    assert len(replayed) == len(direct) > 10_000
    assert np.abs(replayed.points - direct.points).max() < 1e-5


def test_the_mount_convention_turns_a_ros_laser_into_the_tubewatch_sensor() -> None:
    # A ROS laser beam at angle a lies along (cos a, sin a, 0) in the laser frame; TubeWatch's
    # sensor beam at the same angle lies along (0, cos a, sin a).
    for a in np.linspace(-math.pi, math.pi, 9):
        sensor_beam = np.array([0.0, math.cos(a), math.sin(a), 0.0])
        laser_beam = np.array([math.cos(a), math.sin(a), 0.0, 0.0])
        np.testing.assert_allclose(M_LASER_SENSOR @ sensor_beam, laser_beam, atol=1e-15)
    assert np.linalg.det(M_LASER_SENSOR[:3, :3]) == pytest.approx(1.0)


def test_without_tf_static_the_mount_is_unknown_and_orientation_none_is_level(
    tmp_path: Path,
) -> None:
    lines, odometry = numpy_run(n_lines=5, attitude=False)
    run = read_rosbag(write_rosbag_ros2(tmp_path / "bag", lines, odometry))
    assert run.T_body_sensor is None
    assert_same_odometry(run.odometry, odometry)


def test_repeated_odometry_stamps_are_dropped_and_counted(tmp_path: Path) -> None:
    lines, odometry = numpy_run(n_lines=5, attitude=False)
    t = odometry.timestamps_s.copy()
    t[5] = t[4]  # a driver publishing one stamp twice
    run = read_rosbag(write_rosbag_ros2(tmp_path / "bag", lines, Odometry(t, odometry.chainage_m)))
    assert run.duplicate_odometry_stamps == 1
    assert len(run.odometry.timestamps_s) == len(t) - 1
    assert np.all(np.diff(run.odometry.timestamps_s) > 0)


def test_topics_are_chosen_or_refused_by_name(tmp_path: Path) -> None:
    lines, odometry = numpy_run(n_lines=4)
    path = write_rosbag_ros2(
        tmp_path / "bag",
        lines,
        odometry,
        BagLayout(scan_topic="/lidar/scan", odom_topic="/mover/odom"),
    )
    assert read_rosbag(path).scan_topic == "/lidar/scan"  # the only LaserScan topic
    assert read_rosbag(path, scan_topic="/lidar/scan", odom_topic="/mover/odom").lines
    with pytest.raises(RosbagError, match=r"no topic '/scan'.*/lidar/scan \(sensor_msgs/msg"):
        read_rosbag(path, scan_topic="/scan")
    with pytest.raises(RosbagError, match="is nav_msgs/msg/Odometry, not sensor_msgs"):
        read_rosbag(path, scan_topic="/mover/odom")


def copy_bag(
    src: Path,
    dst: Path,
    *,
    keep: set[str],
    silent: Collection[str] = (),
    duplicate_scan_as: str = "",
) -> None:
    """Copy some topics of a ROS2 bag (``silent`` ones without their messages), optionally
    writing /scan twice under two names."""
    typestore = get_typestore(Stores.ROS2_HUMBLE)
    with (
        AnyReader([src], default_typestore=typestore) as reader,
        Writer(dst, version=9) as writer,
    ):
        out = {
            c.topic: writer.add_connection(c.topic, c.msgtype, typestore=typestore)
            for c in reader.connections
            if c.topic in keep
        }
        if duplicate_scan_as:
            out[duplicate_scan_as] = writer.add_connection(
                duplicate_scan_as, "sensor_msgs/msg/LaserScan", typestore=typestore
            )
        for c, ns, raw in reader.messages():
            if c.topic in out and c.topic not in silent:
                writer.write(out[c.topic], ns, raw)
            if c.topic == "/scan" and duplicate_scan_as:
                writer.write(out[duplicate_scan_as], ns, raw)


def test_two_laserscan_topics_need_a_choice(tmp_path: Path) -> None:
    lines, odometry = numpy_run(n_lines=3)
    first = read_rosbag(write_rosbag_ros2(tmp_path / "one", lines, odometry))
    copy_bag(tmp_path / "one", tmp_path / "two", keep={"/scan", "/odom"}, duplicate_scan_as="/s2")
    with pytest.raises(RosbagError, match=r"several sensor_msgs/msg/LaserScan topics.*scan_topic"):
        read_rosbag(tmp_path / "two")
    run = read_rosbag(tmp_path / "two", scan_topic="/s2")
    assert_same_lines(run.lines, first.lines)


def test_a_bag_without_odometry_is_refused(tmp_path: Path) -> None:
    lines, odometry = numpy_run(n_lines=3)
    write_rosbag_ros2(tmp_path / "full", lines, odometry)
    copy_bag(tmp_path / "full", tmp_path / "scans-only", keep={"/scan"})
    with pytest.raises(RosbagError, match="no nav_msgs/msg/Odometry topic; the bag has: /scan"):
        read_rosbag(tmp_path / "scans-only")
    copy_bag(tmp_path / "full", tmp_path / "quiet", keep={"/scan", "/odom"}, silent={"/odom"})
    with pytest.raises(RosbagError, match="topic '/odom' has no messages"):
        read_rosbag(tmp_path / "quiet")


def test_unreadable_and_missing_bags_are_named(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="does not exist"):
        read_rosbag(tmp_path / "absent.bag")
    garbage = tmp_path / "garbage.bag"
    garbage.write_bytes(b"#ROSBAG V2.0\n" + bytes(range(256)) * 4)
    with pytest.raises(RosbagError, match="cannot read ROS bag .*garbage.bag"):
        read_rosbag(garbage)
    not_a_bag = tmp_path / "notes.mcap"
    not_a_bag.write_text("hello")
    with pytest.raises(RosbagError, match="cannot read ROS bag .*notes.mcap"):
        read_rosbag(not_a_bag)
    empty_dir = tmp_path / "folder"
    empty_dir.mkdir()
    with pytest.raises(RosbagError, match="cannot read ROS bag .*folder"):
        read_rosbag(empty_dir)
    (tmp_path / "odd.txt").write_text("x")
    with pytest.raises(RosbagError, match="cannot read ROS bag"):
        read_rosbag(tmp_path / "odd.txt")


def test_a_truncated_bag_is_refused(tmp_path: Path) -> None:
    lines, odometry = numpy_run(n_lines=10)
    path = write_rosbag_ros1(tmp_path / "run.bag", lines, odometry)
    data = path.read_bytes()
    cut = tmp_path / "cut.bag"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(RosbagError, match="cut.bag"):
        read_rosbag(cut)


def test_writers_refuse_bad_requests(tmp_path: Path) -> None:
    lines, odometry = numpy_run(n_lines=3)
    write_rosbag_ros2(tmp_path / "bag", lines, odometry)
    with pytest.raises(FileExistsError, match="never overwritten"):
        write_rosbag_ros2(tmp_path / "bag", lines, odometry)
    with pytest.raises(ValueError, match="must end in .bag"):
        write_rosbag_ros1(tmp_path / "run.db", lines, odometry)
    with pytest.raises(ValueError, match="storage must be"):
        write_rosbag_ros2(tmp_path / "x", lines, odometry, storage="zip")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="cannot be negative"):
        write_rosbag_ros2(tmp_path / "y", lines, Odometry(np.array([-1.0]), np.zeros(1)))
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()
