"""ROS bags (ROS1 ``.bag``, ROS2 folders, ``.mcap`` or ``.db3``) <-> scan lines and odometry.

The mover runs ROS (seed paper, Section 3.2): the LiDAR package publishes
``sensor_msgs/msg/LaserScan``, the motor driver's encoder becomes ``nav_msgs/msg/Odometry``.
Both are read with the ``rosbags`` package, which needs no ROS install.

Conventions:
- Times are each message's ``header.stamp``, never the bag's receive time; beam i of a scan
  fires at stamp + i * time_increment (0 in the message means unknown -> None).
- Chainage is ``pose.pose.position.x`` of the odometry (its frame is the tube frame, x along
  the tube); the attitude is ``pose.pose.orientation``.
- A ROS laser measures angles in its x-y plane from +x towards +y; TubeWatch's sensor frame
  measures them from +y towards +z (types.ScanLine). So T_body_sensor = T_base_laser @ M with
  M taking TubeWatch sensor axes (x, y, z) to laser axes (z, x, y); T_base_laser comes from
  ``/tf_static`` (the chain from the odometry's child frame to the scan's frame).
"""

from __future__ import annotations

import math
import shutil
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from tubewatch.scan.types import Odometry, ScanLine

SCAN_TYPE = "sensor_msgs/msg/LaserScan"
ODOMETRY_TYPE = "nav_msgs/msg/Odometry"
TF_TYPE = "tf2_msgs/msg/TFMessage"
TF_STATIC_TOPIC = "/tf_static"

# TubeWatch sensor axes -> ROS laser axes: p_laser = M @ p_sensor.
M_LASER_SENSOR = np.array(
    [[0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
)


class RosbagError(ValueError):
    """A bag cannot be read as a TubeWatch run; the message names the problem."""


@dataclass(frozen=True, eq=False)
class RosbagRun:
    """What a bag holds for TubeWatch.

    lines: scan lines sorted by header.stamp.
    odometry: samples sorted by header.stamp, strictly increasing (repeated stamps dropped).
    T_body_sensor: (4, 4) float64, sensor -> mover body, from /tf_static; None if the bag
        has no /tf_static chain from the odometry's child frame to the scan's frame.
    min_range_m, max_range_m: the LaserScan's range limits (first message).
    """

    lines: list[ScanLine]
    odometry: Odometry
    T_body_sensor: NDArray[np.float64] | None
    scan_topic: str
    odom_topic: str
    laser_frame_id: str
    base_frame_id: str
    min_range_m: float
    max_range_m: float
    duplicate_odometry_stamps: int
    """Odometry messages dropped because their stamp repeated an earlier one."""


def _stamp_s(header: Any) -> float:
    return float(header.stamp.sec) + 1e-9 * float(header.stamp.nanosec)


def _pick_topic(
    topics: dict[str, str], wanted: str | None, msgtype: str, option: str, path: Path
) -> str:
    if wanted is not None:
        if wanted not in topics:
            listing = ", ".join(f"{t} ({m})" for t, m in sorted(topics.items())) or "none"
            raise RosbagError(f"{path}: no topic {wanted!r}; the bag has: {listing}")
        if topics[wanted] != msgtype:
            raise RosbagError(f"{path}: topic {wanted!r} is {topics[wanted]}, not {msgtype}")
        return wanted
    matches = sorted(t for t, m in topics.items() if m == msgtype)
    if not matches:
        listing = ", ".join(f"{t} ({m})" for t, m in sorted(topics.items())) or "none"
        raise RosbagError(f"{path}: no {msgtype} topic; the bag has: {listing}")
    if len(matches) > 1:
        raise RosbagError(f"{path}: several {msgtype} topics {matches}; pass {option}")
    return matches[0]


def _transform_matrix(transform: Any) -> NDArray[np.float64]:
    r = transform.rotation
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat([r.x, r.y, r.z, r.w]).as_matrix()
    t = transform.translation
    T[:3, 3] = (t.x, t.y, t.z)
    return T


def _mount_from_tf(
    parent_of: dict[str, tuple[str, NDArray[np.float64]]], base: str, laser: str
) -> NDArray[np.float64] | None:
    """T_base_laser by walking from the laser frame up to the base frame, or None."""
    T = np.eye(4)
    frame = laser
    for _ in range(len(parent_of) + 1):
        if frame == base:
            return T
        if frame not in parent_of:
            return None
        parent, T_parent_frame = parent_of[frame]
        T = T_parent_frame @ T
        frame = parent
    return None  # a cycle in the tree


def read_rosbag(
    path: str | Path, *, scan_topic: str | None = None, odom_topic: str | None = None
) -> RosbagRun:
    """Read a ROS1 or ROS2 bag's LaserScan and Odometry topics (and /tf_static if present).

    path: a ROS1 ``.bag`` file, a ROS2 bag folder (with metadata.yaml), or a ROS2 ``.mcap``
        or ``.db3`` storage file.
    scan_topic, odom_topic: which topics to use; None picks the only topic of the right type.
    Raises FileNotFoundError if the path is absent, RosbagError for everything else.
    """
    from rosbags.highlevel import AnyReader, AnyReaderError
    from rosbags.typesys import Stores, get_typestore

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"ROS bag {path} does not exist")
    try:
        # Humble's definitions decode ROS1 bags too; the bags' own definitions win if present.
        reader = AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        reader.open()
    except (AnyReaderError, OSError, ValueError, KeyError) as err:
        raise RosbagError(f"cannot read ROS bag {path}: {err}") from None
    try:
        topics = {c.topic: c.msgtype for c in reader.connections}
        scan = _pick_topic(topics, scan_topic, SCAN_TYPE, "scan_topic", path)
        odom = _pick_topic(topics, odom_topic, ODOMETRY_TYPE, "odom_topic", path)
        wanted = {scan, odom}
        if topics.get(TF_STATIC_TOPIC) == TF_TYPE:
            wanted.add(TF_STATIC_TOPIC)
        connections = [c for c in reader.connections if c.topic in wanted]
        scans: list[Any] = []
        odoms: list[Any] = []
        tfs: list[Any] = []
        sink = {scan: scans, odom: odoms, TF_STATIC_TOPIC: tfs}
        for connection, _, raw in reader.messages(connections=connections):
            sink[connection.topic].append(reader.deserialize(raw, connection.msgtype))
    except RosbagError:
        raise
    except Exception as err:  # rosbags raises many kinds on a damaged bag; name the bag
        raise RosbagError(f"cannot read ROS bag {path}: {type(err).__name__}: {err}") from None
    finally:
        reader.close()

    if not scans:
        raise RosbagError(f"{path}: topic {scan!r} has no messages")
    if not odoms:
        raise RosbagError(f"{path}: topic {odom!r} has no messages")
    lines = sorted((_scan_line(m, i, path) for i, m in enumerate(scans)), key=_line_time)
    odometry, duplicates = _odometry(odoms, path)

    laser_frame = scans[0].header.frame_id.lstrip("/")
    base_frame = odoms[0].child_frame_id.lstrip("/")
    parent_of = {
        t.child_frame_id.lstrip("/"): (
            t.header.frame_id.lstrip("/"),
            _transform_matrix(t.transform),
        )
        for message in tfs
        for t in message.transforms
    }
    T_base_laser = _mount_from_tf(parent_of, base_frame, laser_frame) if parent_of else None
    return RosbagRun(
        lines=lines,
        odometry=odometry,
        T_body_sensor=None if T_base_laser is None else T_base_laser @ M_LASER_SENSOR,
        scan_topic=scan,
        odom_topic=odom,
        laser_frame_id=laser_frame,
        base_frame_id=base_frame,
        min_range_m=float(scans[0].range_min),
        max_range_m=float(scans[0].range_max),
        duplicate_odometry_stamps=duplicates,
    )


def _line_time(line: ScanLine) -> float:
    return line.timestamp_s


def _scan_line(message: Any, index: int, path: Path) -> ScanLine:
    t = _stamp_s(message.header)
    for name in ("angle_min", "angle_increment", "time_increment"):
        if not math.isfinite(getattr(message, name)):
            raise RosbagError(
                f"{path}: LaserScan message {index} has {name} = {getattr(message, name)}"
            )
    ranges = np.asarray(message.ranges, dtype=np.float32)
    intensities = np.asarray(message.intensities, dtype=np.float32)
    if len(intensities) not in (0, len(ranges)):
        raise RosbagError(
            f"{path}: LaserScan message {index} has {len(intensities)} intensities "
            f"for {len(ranges)} ranges"
        )
    return ScanLine(
        timestamp_s=t,
        angle_min_rad=float(message.angle_min),
        angle_increment_rad=float(message.angle_increment),
        ranges_m=ranges.copy(),
        intensities=intensities.copy() if len(intensities) else None,
        # ROS leaves time_increment at 0 when the driver does not know it.
        time_increment_s=float(message.time_increment) if message.time_increment > 0 else None,
    )


def _odometry(messages: list[Any], path: Path) -> tuple[Odometry, int]:
    t = np.array([_stamp_s(m.header) for m in messages])
    chainage = np.array([m.pose.pose.position.x for m in messages], dtype=np.float64)
    q = np.array(
        [(o.w, o.x, o.y, o.z) for o in (m.pose.pose.orientation for m in messages)],
        dtype=np.float64,
    )
    finite = np.isfinite(t) & np.isfinite(chainage) & np.isfinite(q).all(axis=1)
    if not finite.all():
        bad = int(np.flatnonzero(~finite)[0])
        raise RosbagError(f"{path}: Odometry message {bad} holds NaN or inf")
    order = np.argsort(t, kind="stable")
    t, chainage, q = t[order], chainage[order], q[order]
    keep = np.ones(len(t), dtype=bool)
    keep[1:] = np.diff(t) > 0
    t, chainage, q = t[keep], chainage[keep], q[keep]
    norms = np.linalg.norm(q, axis=1)
    if (norms < 1e-6).all():
        attitude = None  # the driver filled in no orientation at all
    elif (norms < 1e-6).any():
        bad = int(np.flatnonzero(norms < 1e-6)[0])
        raise RosbagError(
            f"{path}: Odometry sample {bad} (by time) has a zero orientation while others have one"
        )
    else:
        attitude = q / norms[:, None]
    return Odometry(t, chainage, attitude), int((~keep).sum())


# --- writing ----------------------------------------------------------------------------------


def _messages(
    typestore: Any, lines: Sequence[ScanLine], odometry: Odometry, layout: BagLayout, *, ros1: bool
) -> Iterator[tuple[int, str, Any]]:
    """(receive time ns, topic, message) in receive-time order."""
    types = typestore.types
    Time = types["builtin_interfaces/msg/Time"]
    Header = types["std_msgs/msg/Header"]

    def header(t_s: float, frame_id: str, seq: int) -> Any:
        ns = round(t_s * 1e9)
        stamp = Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)
        if ros1:
            return Header(seq=seq, stamp=stamp, frame_id=frame_id)
        return Header(stamp=stamp, frame_id=frame_id)

    def received(t_s: float) -> int:
        return round((t_s + layout.receive_delay_s) * 1e9)

    events: list[tuple[int, int, str, Any]] = []
    if layout.T_body_sensor is not None:
        T = np.asarray(layout.T_body_sensor, dtype=np.float64) @ np.linalg.inv(M_LASER_SENSOR)
        x, y, z, w = Rotation.from_matrix(T[:3, :3]).as_quat()
        Vector3 = types["geometry_msgs/msg/Vector3"]
        Quaternion = types["geometry_msgs/msg/Quaternion"]
        t0 = min([odometry.timestamps_s[0], *(line.timestamp_s for line in lines[:1])])
        tf = types["geometry_msgs/msg/TransformStamped"](
            header=header(t0, layout.base_frame_id, 0),
            child_frame_id=layout.laser_frame_id,
            transform=types["geometry_msgs/msg/Transform"](
                translation=Vector3(x=T[0, 3], y=T[1, 3], z=T[2, 3]),
                rotation=Quaternion(x=x, y=y, z=z, w=w),
            ),
        )
        events.append((received(t0), 0, TF_STATIC_TOPIC, types[TF_TYPE](transforms=[tf])))

    times = np.array([line.timestamp_s for line in lines])
    scan_time = float(np.median(np.diff(times))) if len(times) > 1 else 0.0
    LaserScan = types[SCAN_TYPE]
    for i, line in enumerate(lines):
        ranges = np.asarray(line.ranges_m, dtype=np.float32)
        n = len(ranges)
        message = LaserScan(
            header=header(line.timestamp_s, layout.laser_frame_id, i),
            angle_min=line.angle_min_rad,
            angle_max=line.angle_min_rad + max(n - 1, 0) * line.angle_increment_rad,
            angle_increment=line.angle_increment_rad,
            time_increment=line.time_increment_s or 0.0,
            scan_time=scan_time,
            range_min=layout.min_range_m,
            range_max=layout.max_range_m,
            ranges=ranges,
            intensities=(
                np.asarray(line.intensities, dtype=np.float32)
                if line.intensities is not None
                else np.empty(0, np.float32)
            ),
        )
        events.append((received(line.timestamp_s), 1, layout.scan_topic, message))

    Point = types["geometry_msgs/msg/Point"]
    Quaternion = types["geometry_msgs/msg/Quaternion"]
    Pose = types["geometry_msgs/msg/Pose"]
    Twist = types["geometry_msgs/msg/Twist"]
    Vector3 = types["geometry_msgs/msg/Vector3"]
    Odom = types[ODOMETRY_TYPE]
    zero = Vector3(x=0.0, y=0.0, z=0.0)
    for i, (t_s, chainage) in enumerate(
        zip(odometry.timestamps_s, odometry.chainage_m, strict=True)
    ):
        w, x, y, z = (
            (1.0, 0.0, 0.0, 0.0) if odometry.attitude_wxyz is None else odometry.attitude_wxyz[i]
        )
        message = Odom(
            header=header(float(t_s), layout.odom_frame_id, i),
            child_frame_id=layout.base_frame_id,
            pose=types["geometry_msgs/msg/PoseWithCovariance"](
                pose=Pose(
                    position=Point(x=float(chainage), y=0.0, z=0.0),
                    orientation=Quaternion(x=float(x), y=float(y), z=float(z), w=float(w)),
                ),
                covariance=np.zeros(36),
            ),
            twist=types["geometry_msgs/msg/TwistWithCovariance"](
                twist=Twist(linear=zero, angular=zero), covariance=np.zeros(36)
            ),
        )
        events.append((received(float(t_s)), 2, layout.odom_topic, message))
    events.sort(key=lambda e: (e[0], e[1]))
    for ns, _, topic, message in events:
        yield ns, topic, message


def _check_write_inputs(
    lines: Sequence[ScanLine], odometry: Odometry, receive_delay_s: float
) -> None:
    if len(odometry.timestamps_s) == 0:
        raise ValueError("odometry is empty: a bag needs at least one Odometry message")
    if not math.isfinite(receive_delay_s) or receive_delay_s < 0:
        raise ValueError(f"receive_delay_s must be finite and >= 0, got {receive_delay_s}")
    if any(line.timestamp_s < 0 for line in lines) or odometry.timestamps_s.min() < 0:
        raise ValueError("ROS stamps cannot be negative: shift the run's times before writing")


def _remove_partial(path: Path) -> None:
    """A failed write leaves no half bag behind (the path did not exist before)."""
    if path.is_dir():
        shutil.rmtree(path, ignore_errors=True)
    else:
        path.unlink(missing_ok=True)


@dataclass(frozen=True)
class BagLayout:
    """How a written bag names and times what it holds (ROS conventions by default)."""

    T_body_sensor: NDArray[np.float64] | None = None
    """(4, 4) sensor -> mover body; written to /tf_static as base -> laser (none: no TF)."""
    scan_topic: str = "/scan"
    odom_topic: str = "/odom"
    laser_frame_id: str = "laser"
    base_frame_id: str = "base_link"
    odom_frame_id: str = "odom"
    min_range_m: float = 0.05
    max_range_m: float = 10.0
    receive_delay_s: float = 0.0
    """The bag's receive times lag the header stamps by this much (as a wireless link
    would), to check that readers use the stamps."""


def write_rosbag_ros2(
    path: str | Path,
    lines: Sequence[ScanLine],
    odometry: Odometry,
    layout: BagLayout = BagLayout(),
    *,
    storage: Literal["sqlite3", "mcap"] = "sqlite3",
) -> Path:
    """Write lines and odometry as a ROS2 bag folder (LaserScan, Odometry, /tf_static).

    Returns the bag folder. Refuses to overwrite an existing path.
    """
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    if storage not in ("sqlite3", "mcap"):
        raise ValueError(f"storage must be 'sqlite3' or 'mcap', got {storage!r}")
    typestore = get_typestore(Stores.ROS2_HUMBLE)
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    path = Path(path)
    _write_bag(
        path,
        lambda: Writer(path, version=9, storage_plugin=plugin),
        typestore,
        typestore.serialize_cdr,
        lines,
        odometry,
        layout,
        ros1=False,
    )
    return path


def write_rosbag_ros1(
    path: str | Path, lines: Sequence[ScanLine], odometry: Odometry, layout: BagLayout = BagLayout()
) -> Path:
    """Write lines and odometry as a ROS1 ``.bag`` file (LaserScan, Odometry, /tf_static)."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    path = Path(path)
    if path.suffix != ".bag":
        raise ValueError(f"a ROS1 bag's name must end in .bag, got {path.name!r}")
    typestore = get_typestore(Stores.ROS1_NOETIC)
    # Noetic's store lacks tf2_msgs; its definition is one line (as in ROS1's tf2_msgs package).
    typestore.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", TF_TYPE))
    _write_bag(
        path,
        lambda: Writer(path),
        typestore,
        typestore.serialize_ros1,
        lines,
        odometry,
        layout,
        ros1=True,
    )
    return path


def _write_bag(
    path: Path,
    open_writer: Callable[[], Any],
    typestore: Any,
    serialize: Callable[[Any, str], bytes | memoryview],
    lines: Sequence[ScanLine],
    odometry: Odometry,
    layout: BagLayout,
    *,
    ros1: bool,
) -> None:
    """Every message through ``open_writer()``'s writer; a failed write leaves nothing."""
    _check_write_inputs(lines, odometry, layout.receive_delay_s)
    if path.exists():
        raise FileExistsError(f"{path} exists; a bag is never overwritten")
    try:
        with open_writer() as writer:
            connections: dict[str, Any] = {}
            for ns, topic, message in _messages(typestore, lines, odometry, layout, ros1=ros1):
                if topic not in connections:
                    connections[topic] = writer.add_connection(
                        topic, message.__msgtype__, typestore=typestore
                    )
                writer.write(connections[topic], ns, serialize(message, message.__msgtype__))
    except BaseException:
        _remove_partial(path)
        raise
