"""Scan lines of the 2D LiDAR + odometry of the mover -> one 3D point cloud (seed paper, Sec. 3.3).

The paper builds its 3D model from the mover's travelled distance (x, from the wheel encoder) and
the 2D LiDAR's y-z profile. We do the same, per beam:

    p_tube = [chainage(t_i), 0, 0] + R_tube_body(t_i) @ (T_body_sensor @ p_sensor_i)
    p_sensor_i = r_i * [0, cos(theta_i), sin(theta_i)]

with theta_i = angle_min + i * angle_increment (from the sensor's +y towards +z) and
t_i = timestamp + i * time_increment. Chainage is interpolated linearly and the IMU attitude with
slerp at each beam's *own* time (the deskew: at 1.7 m/s and 20 Hz the mover travels 85 mm during
one rotation). Beams outside the odometry's time span are dropped, never extrapolated.

Frames: the tube frame is right-handed, x along the tube, y across, z up. Output points are local
to ``origin = (chainage_origin_m, 0, 0)`` because float32 loses millimetres far from zero.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, Field, model_validator

from tubewatch.scan.types import (
    Odometry,
    PointCloud,
    ProgressFn,
    RigidMatrix4,
    ScanLine,
    no_progress,
)

logger = logging.getLogger(__name__)

_CHUNK = 1 << 17
"""Beams placed per chunk."""


def rpy_to_matrix(roll_rad: float, pitch_rad: float, yaw_rad: float) -> NDArray[np.float64]:
    """(3, 3) rotation R = Rz(yaw) @ Ry(pitch) @ Rx(roll) (fixed axes x, y, z; as URDF / ROS)."""
    cr, sr = math.cos(roll_rad), math.sin(roll_rad)
    cp, sp = math.cos(pitch_rad), math.sin(pitch_rad)
    cy, sy = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


class MountParams(BaseModel, frozen=True):
    """Where the LiDAR sits on the mover: T_body_sensor maps sensor coordinates into the body.

    Either ``translation_m`` + ``rpy_deg`` (roll, pitch, yaw about the body's fixed x, y, z axes),
    or a full 4x4 ``matrix`` (row-major), which then wins.
    """

    translation_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    matrix: RigidMatrix4 | None = None

    def as_matrix(self) -> NDArray[np.float64]:
        """T_body_sensor: (4, 4) float64 homogeneous transform, sensor -> mover body."""
        if self.matrix is not None:
            return np.asarray(self.matrix, dtype=np.float64)
        T = np.eye(4)
        T[:3, :3] = rpy_to_matrix(*np.radians(self.rpy_deg))
        T[:3, 3] = self.translation_m
        return T


class AssembleParams(BaseModel, frozen=True):
    """Parameters of the assembly stage. Ranges in metres, rates in hertz."""

    mount: MountParams = MountParams()
    min_range_m: float = Field(0.05, ge=0.0)
    max_range_m: float = Field(10.0, gt=0.0)
    pulse_rate_hz: float = Field(75_000.0, gt=0.0)
    """Used for the beam timing of lines whose ``time_increment_s`` is None."""
    deskew: bool = True
    """False places every beam of a line at the line's first timestamp (for comparison only)."""

    @model_validator(mode="after")
    def _range_order(self) -> AssembleParams:
        if self.min_range_m >= self.max_range_m:
            raise ValueError(
                f"min_range_m ({self.min_range_m}) must be below max_range_m ({self.max_range_m})"
            )
        return self


@dataclass(frozen=True)
class AssembleStats:
    """What happened to the beams: every beam is either a point or counted in one drop reason."""

    n_lines: int
    n_beams: int
    n_points: int
    n_nonfinite: int
    """NaN or inf ranges (no return)."""
    n_out_of_range: int
    """Finite ranges outside [min_range_m, max_range_m]."""
    n_outside_odometry: int
    """Beams whose (pose) time lies outside the odometry's time span."""

    def __add__(self, other: AssembleStats) -> AssembleStats:
        return AssembleStats(
            self.n_lines + other.n_lines,
            self.n_beams + other.n_beams,
            self.n_points + other.n_points,
            self.n_nonfinite + other.n_nonfinite,
            self.n_out_of_range + other.n_out_of_range,
            self.n_outside_odometry + other.n_outside_odometry,
        )


_NO_STATS = AssembleStats(0, 0, 0, 0, 0, 0)


@dataclass(frozen=True, eq=False)
class AssembleResult:
    """The assembled cloud and the account of dropped beams."""

    cloud: PointCloud
    stats: AssembleStats


# --- quaternions (w, x, y, z), vectorised ------------------------------------------------------


def slerp_wxyz(
    q0: NDArray[np.float64],
    q1: NDArray[np.float64],
    w: NDArray[np.float64],
    index: NDArray[np.intp] | None = None,
) -> NDArray[np.float64]:
    """Spherical linear interpolation between unit quaternions (w, x, y, z).

    q0, q1: (M, 4) interval ends; w: (N,) fractions in [0, 1]; index: (N,) interval of each w
    (default: N == M, row by row). Returns (N, 4).
    """
    return np.stack(_slerp_columns(q0, q1, w, index), axis=1)


def rotate_wxyz(q: NDArray[np.float64], v: NDArray[np.float64]) -> NDArray[np.float64]:
    """Rotate vectors v (N, 3) by unit quaternions q (N, 4) wxyz; returns (N, 3)."""
    return np.stack(_rotate_columns(tuple(q.T), v[:, 0], v[:, 1], v[:, 2]), axis=1)


_Columns = tuple[NDArray[np.float64], ...]


def _slerp_columns(
    q0: NDArray[np.float64],
    q1: NDArray[np.float64],
    w: NDArray[np.float64],
    index: NDArray[np.intp] | None,
) -> _Columns:
    # The angle of each interval is computed once, so many beams in few odometry intervals
    # cost little more than two sines per beam.
    dot = np.einsum("ij,ij->i", q0, q1)
    # q and -q are the same rotation: take the short way round.
    q1 = np.where((dot < 0.0)[:, None], -q1, q1)
    angle = np.arccos(np.clip(np.abs(dot), 0.0, 1.0))
    sin_angle = np.sin(angle)
    # Nearly equal ends: sin(angle) -> 0, where linear interpolation is exact to rounding.
    near = sin_angle < 1e-9
    inv_sin = 1.0 / np.where(near, 1.0, sin_angle)
    if index is None:
        index = np.arange(len(q0))
    th, inv, lin = angle[index], inv_sin[index], near[index]
    a = np.sin((1.0 - w) * th) * inv
    b = np.sin(w * th) * inv
    np.copyto(a, 1.0 - w, where=lin)
    np.copyto(b, w, where=lin)
    # Component by component: contiguous (N,) arrays are much faster than (N, 4) rows.
    return tuple(a * q0[:, c][index] + b * q1[:, c][index] for c in range(4))


def _rotate_columns(
    q: _Columns, x: NDArray[np.float64], y: NDArray[np.float64], z: NDArray[np.float64]
) -> _Columns:
    # v' = v + w t + u x t with t = 2 u x v (u the vector part), per component: several times
    # faster than np.cross on (N, 3) arrays.
    qw, qx, qy, qz = q
    tx = 2.0 * (qy * z - qz * y)
    ty = 2.0 * (qz * x - qx * z)
    tz = 2.0 * (qx * y - qy * x)
    return (
        x + qw * tx + (qy * tz - qz * ty),
        y + qw * ty + (qz * tx - qx * tz),
        z + qw * tz + (qx * ty - qy * tx),
    )


# --- shared core: flatten lines, place beams ----------------------------------------------------


@dataclass(frozen=True, eq=False)
class _Beams:
    """All beams of a batch of lines, flattened: arrays of shape (N,)."""

    line: NDArray[np.int32]
    time_s: NDArray[np.float64]
    pose_time_s: NDArray[np.float64]
    angle_rad: NDArray[np.float64]
    range_m: NDArray[np.float32]
    intensity: NDArray[np.float32] | None


def _beam_times(line: ScanLine, params: AssembleParams) -> tuple[float, float]:
    """(time increment, time of the last beam) of one line, checked."""
    dt = line.time_increment_s if line.time_increment_s is not None else 1.0 / params.pulse_rate_hz
    if not (math.isfinite(dt) and dt >= 0.0):
        raise ValueError(f"scan line time_increment_s must be finite and >= 0, got {dt}")
    return dt, line.timestamp_s + max(len(line.ranges_m) - 1, 0) * dt


def _flatten(lines: Sequence[ScanLine], first_index: int, params: AssembleParams) -> _Beams:
    counts = np.empty(len(lines), dtype=np.int64)
    t0 = np.empty(len(lines))
    dt = np.empty(len(lines))
    a0 = np.empty(len(lines))
    da = np.empty(len(lines))
    ranges: list[NDArray[np.float32]] = []
    intensities: list[NDArray[np.float32]] = []
    for k, line in enumerate(lines):
        r = np.asarray(line.ranges_m, dtype=np.float32)
        if r.ndim != 1:
            raise ValueError(f"scan line {first_index + k}: ranges_m must be 1-D, got {r.shape}")
        for name in ("timestamp_s", "angle_min_rad", "angle_increment_rad"):
            if not math.isfinite(getattr(line, name)):
                raise ValueError(f"scan line {first_index + k}: {name} is not finite")
        counts[k] = len(r)
        t0[k] = line.timestamp_s
        dt[k] = _beam_times(line, params)[0]
        a0[k] = line.angle_min_rad
        da[k] = line.angle_increment_rad
        ranges.append(r)
        if line.intensities is not None:
            inten = np.asarray(line.intensities, dtype=np.float32)
            if inten.shape != r.shape:
                raise ValueError(
                    f"scan line {first_index + k}: {inten.shape[0] if inten.ndim else 0} "
                    f"intensities for {len(r)} ranges"
                )
            intensities.append(inten)
    n = int(counts.sum())
    starts = np.cumsum(counts) - counts
    beam = np.arange(n, dtype=np.float64) - np.repeat(starts, counts)
    time_s = np.repeat(t0, counts) + beam * np.repeat(dt, counts)
    return _Beams(
        line=np.repeat(np.arange(first_index, first_index + len(lines), dtype=np.int32), counts),
        time_s=time_s,
        pose_time_s=time_s if params.deskew else np.repeat(t0, counts),
        angle_rad=np.repeat(a0, counts) + beam * np.repeat(da, counts),
        range_m=np.concatenate(ranges) if ranges else np.empty(0, np.float32),
        # Intensity is kept only when every line has it: a partly filled field would mislead.
        intensity=np.concatenate(intensities) if lines and len(intensities) == len(lines) else None,
    )


def check_odometry(odometry: Odometry, *, unit_tolerance: float | None = None) -> Odometry:
    """The odometry checked, as float64 arrays, wherever it enters (assembly, the mover client).

    Timestamps (M,) and chainage (M,) finite, M >= 1, time increasing strictly; attitude (M, 4)
    or None. Attitudes are normalised; with ``unit_tolerance`` they are kept as given and one
    farther than that from unit norm is refused (the stream protocol sends unit quaternions).
    """
    ts = np.asarray(odometry.timestamps_s, dtype=np.float64)
    ch = np.asarray(odometry.chainage_m, dtype=np.float64)
    if ts.ndim != 1 or len(ts) == 0:
        raise ValueError(f"odometry timestamps_s must be non-empty and 1-D, got shape {ts.shape}")
    if ch.shape != ts.shape:
        raise ValueError(f"odometry has {len(ts)} timestamps but chainage_m of shape {ch.shape}")
    if not (np.all(np.isfinite(ts)) and np.all(np.isfinite(ch))):
        raise ValueError("odometry timestamps_s / chainage_m contain NaN or inf")
    steps = np.diff(ts)
    if np.any(steps <= 0.0):
        i = int(np.argmax(steps <= 0.0)) + 1
        raise ValueError(
            f"odometry time does not increase: sample {i} (t={ts[i]!r} s) is not after "
            f"sample {i - 1} (t={ts[i - 1]!r} s)"
        )
    if odometry.attitude_wxyz is None:
        return Odometry(ts, ch, None)
    q = np.asarray(odometry.attitude_wxyz, dtype=np.float64)
    if q.shape != (len(ts), 4):
        raise ValueError(f"odometry attitude_wxyz must have shape ({len(ts)}, 4), got {q.shape}")
    norm = np.linalg.norm(q, axis=1)
    if not np.all(np.isfinite(norm)) or np.any(norm < 1e-6):
        raise ValueError("odometry attitude_wxyz holds NaN, inf or zero quaternions")
    if unit_tolerance is None:
        return Odometry(ts, ch, q / norm[:, None])
    if np.any(np.abs(norm - 1.0) > unit_tolerance):
        i = int(np.argmax(np.abs(norm - 1.0) > unit_tolerance))
        raise ValueError(f"odometry attitude {i} is not a unit quaternion (norm {norm[i]:.6f})")
    return Odometry(ts, ch, q)


def _odometry_arrays(
    odometry: Odometry,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64] | None]:
    odo = check_odometry(odometry)
    return odo.timestamps_s, odo.chainage_m, odo.attitude_wxyz


def _classify(
    beams: _Beams, span_s: tuple[float, float] | None, params: AssembleParams, n_lines: int
) -> tuple[NDArray[np.bool_], AssembleStats]:
    """Which beams become points, and the count of each drop reason (span None: no odometry)."""
    r = beams.range_m
    finite = np.isfinite(r)
    in_range = finite & (r >= params.min_range_m) & (r <= params.max_range_m)
    if span_s is None:
        covered = np.zeros(len(r), dtype=bool)
    else:
        covered = (beams.pose_time_s >= span_s[0]) & (beams.pose_time_s <= span_s[1])
    keep = in_range & covered
    stats = AssembleStats(
        n_lines=n_lines,
        n_beams=len(keep),
        n_points=int(keep.sum()),
        n_nonfinite=int((~finite).sum()),
        n_out_of_range=int((finite & ~in_range).sum()),
        n_outside_odometry=int((in_range & ~covered).sum()),
    )
    return keep, stats


def _place(
    beams: _Beams,
    odometry: tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64] | None],
    params: AssembleParams,
    origin_m: float,
    n_lines: int,
    on_progress: Callable[[float], None] = lambda fraction: None,
) -> AssembleResult:
    """Beams -> points local to (origin_m, 0, 0), dropping what cannot be placed."""
    ts, ch, q = odometry
    keep, stats = _classify(beams, (ts[0], ts[-1]), params, n_lines)

    if len(ts) == 1:
        # One sample: only beams at exactly that time are covered (w = 0); a dummy second sample
        # with the same pose keeps the interval arithmetic free of 0 / 0.
        ts, ch = np.array([ts[0], ts[0] + 1.0]), np.repeat(ch, 2)
        q = None if q is None else np.repeat(q, 2, axis=0)
    T = params.mount.as_matrix()
    kept = np.flatnonzero(keep)
    points = np.empty((len(kept), 3), dtype=np.float32)
    # Chunks keep the temporaries small: fresh memory costs more here than the arithmetic.
    for start in range(0, len(kept), _CHUNK):
        sel = kept[start : start + _CHUNK]
        r, angle, t = beams.range_m[sel], beams.angle_rad[sel], beams.pose_time_s[sel]
        points[start : start + len(sel)] = _place_chunk(r, angle, t, (ts, ch, q), T, origin_m)
        on_progress((start + len(sel)) / len(kept))

    fields: dict[str, NDArray[np.generic]] = {
        "timestamp_s": beams.time_s[keep],
        "line": beams.line[keep],
    }
    if beams.intensity is not None:
        fields["intensity"] = beams.intensity[keep]
    cloud = PointCloud(points, fields, np.array([origin_m, 0.0, 0.0]), viewpoint=mount_viewpoint(T))
    return AssembleResult(cloud, stats)


def mount_viewpoint(T_body_sensor: NDArray[np.float64]) -> NDArray[np.float64]:
    """(7,) the PCD VIEWPOINT of a scan assembled through this mount: the sensor's place in the
    cross-section (x 0: it moves along the tube) and its orientation (qw qx qy qz), for a level
    mover. It records the scanner's axis in the files the core writes."""
    T = np.asarray(T_body_sensor, dtype=np.float64)
    return np.array([0.0, T[1, 3], T[2, 3], *_quaternion_wxyz(T[:3, :3])])


def _quaternion_wxyz(R: NDArray[np.float64]) -> NDArray[np.float64]:
    """Unit quaternion (w, x, y, z) of a rotation matrix (3, 3) (Shepperd's method)."""
    tr = float(np.trace(R))
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(max(1.0 + R[i, i] - R[j, j] - R[k, k], 1e-12))
        q = [0.0, 0.0, 0.0, 0.0]
        q[0] = (R[k, j] - R[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (R[j, i] + R[i, j]) / s
        q[1 + k] = (R[k, i] + R[i, k]) / s
    out = np.asarray(q, dtype=np.float64)
    return out / np.linalg.norm(out) * (1.0 if out[0] >= 0 else -1.0)


def _place_chunk(
    range_m: NDArray[np.float32],
    angle_rad: NDArray[np.float64],
    pose_time_s: NDArray[np.float64],
    odometry: tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64] | None],
    T_body_sensor: NDArray[np.float64],
    origin_m: float,
) -> NDArray[np.float64]:
    """(n, 3) local tube coordinates of n covered beams; the odometry has >= 2 samples."""
    ts, ch, q = odometry
    r = range_m.astype(np.float64)
    T = T_body_sensor
    # p_body = T_body_sensor @ [0, r cos, r sin, 1]: only the sensor's y and z columns matter.
    y_s, z_s = r * np.cos(angle_rad), r * np.sin(angle_rad)
    x, y, z = (y_s * T[i, 1] + z_s * T[i, 2] + T[i, 3] for i in range(3))
    # Interval j = [ts[j], ts[j + 1]] holds the beam; one exactly on the last sample gets w = 1.
    j = np.clip(np.searchsorted(ts, pose_time_s, side="right") - 1, 0, len(ts) - 2)
    w = (pose_time_s - ts[j]) / (ts[j + 1] - ts[j])
    if q is not None:
        x, y, z = _rotate_columns(_slerp_columns(q[:-1], q[1:], w, j), x, y, z)
    # Subtract the origin in float64 before the float32 cast so millimetres survive at 10 km.
    ch0 = ch - origin_m
    x = x + ch0[j] + w * (ch0[j + 1] - ch0[j])
    return np.stack((x, y, z), axis=1)


def _log_drops(stats: AssembleStats) -> None:
    if stats.n_outside_odometry:
        logger.warning(
            "assemble: dropped %d of %d beams outside the odometry's time span (not extrapolated)",
            stats.n_outside_odometry,
            stats.n_beams,
        )
    logger.info(
        "assemble: %d lines, %d beams -> %d points (%d no return, %d out of range, %d no odometry)",
        stats.n_lines,
        stats.n_beams,
        stats.n_points,
        stats.n_nonfinite,
        stats.n_out_of_range,
        stats.n_outside_odometry,
    )


# --- public API ---------------------------------------------------------------------------------


def assemble_with_stats(
    lines: Sequence[ScanLine],
    odometry: Odometry,
    params: AssembleParams = AssembleParams(),
    *,
    chainage_origin_m: float | None = None,
    on_progress: ProgressFn = no_progress,
) -> AssembleResult:
    """:func:`assemble`, also returning how many beams were dropped and why."""
    on_progress(0.0, "assemble")
    odo = _odometry_arrays(odometry)
    origin = float(math.floor(odo[1][0])) if chainage_origin_m is None else chainage_origin_m
    if not math.isfinite(origin):
        raise ValueError(f"chainage_origin_m must be finite, got {origin}")
    beams = _flatten(lines, 0, params)
    on_progress(0.1, "assemble")
    result = _place(
        beams, odo, params, origin, len(lines), lambda f: on_progress(0.1 + 0.9 * f, "assemble")
    )
    _log_drops(result.stats)
    on_progress(1.0, "assemble")
    return result


def assemble(
    lines: Sequence[ScanLine],
    odometry: Odometry,
    params: AssembleParams = AssembleParams(),
    *,
    chainage_origin_m: float | None = None,
    on_progress: ProgressFn = no_progress,
) -> PointCloud:
    """Assemble scan lines into one cloud in the tube frame, local to a chainage origin.

    lines: the LiDAR rotations (any order); beam i of a line is at angle_min + i * increment,
        fired at timestamp_s + i * time_increment_s (None -> 1 / params.pulse_rate_hz).
    odometry: chainage_m (M,) and optional attitude_wxyz (M, 4) at strictly increasing
        timestamps_s (M,); interpolated at each beam's time (line start if not params.deskew).
    chainage_origin_m: x of the local origin; default the first odometry chainage rounded down
        to the metre.

    Returns a PointCloud: points (N, 3) float32, metres, tube frame minus origin
    (chainage_origin_m, 0, 0); fields "timestamp_s" (N,) float64 (each beam's own time),
    "line" (N,) int32 (index into ``lines``) and "intensity" (N,) float32 if every line has it.
    NaN / inf ranges, ranges outside [min_range_m, max_range_m] and beams outside the odometry's
    time span are dropped; the counts are logged (and returned by :func:`assemble_with_stats`).
    """
    return assemble_with_stats(
        lines, odometry, params, chainage_origin_m=chainage_origin_m, on_progress=on_progress
    ).cloud


class StreamAssembler:
    """Incremental :func:`assemble` for live ingest: the same math, fed in arrival order.

    Call :meth:`add_odometry` and :meth:`add_scan_line` as data arrives; :meth:`drain` returns the
    points of every line whose beams the odometry now covers, keeping later lines pending. Time
    must not go backwards in either stream (ValueError). Lines are numbered in arrival order, so
    the concatenated drains equal ``assemble(all_lines, all_odometry)``.
    """

    def __init__(
        self, params: AssembleParams = AssembleParams(), *, chainage_origin_m: float | None = None
    ) -> None:
        self.params = params
        self.chainage_origin_m = chainage_origin_m
        self._ts: list[float] = []
        self._ch: list[float] = []
        self._q: list[tuple[float, float, float, float]] = []
        self._has_attitude: bool | None = None
        self._pending: deque[tuple[ScanLine, float]] = deque()
        self._next_line = 0
        self._last_line_t = -math.inf
        self.stats = _NO_STATS
        """Totals over every drain so far."""

    @property
    def pending_lines(self) -> int:
        """Lines received but not yet covered by odometry."""
        return len(self._pending)

    def add_odometry(
        self,
        timestamp_s: float,
        chainage_m: float,
        attitude_wxyz: Sequence[float] | NDArray[np.float64] | None = None,
    ) -> None:
        """One odometry sample; timestamps must increase strictly, attitude always or never."""
        if not (math.isfinite(timestamp_s) and math.isfinite(chainage_m)):
            raise ValueError(f"odometry sample t={timestamp_s}, chainage={chainage_m} not finite")
        if self._ts and timestamp_s <= self._ts[-1]:
            raise ValueError(
                f"odometry time goes backwards: sample at t={timestamp_s!r} s is not after the "
                f"previous one at t={self._ts[-1]!r} s"
            )
        has = attitude_wxyz is not None
        if self._has_attitude is not None and has != self._has_attitude:
            raise ValueError("odometry attitude must be given with every sample or with none")
        self._has_attitude = has
        if attitude_wxyz is not None:
            q = np.asarray(attitude_wxyz, dtype=np.float64).reshape(-1)
            if q.shape != (4,):
                raise ValueError(f"attitude_wxyz must have 4 values (w, x, y, z), got {q.shape}")
            self._q.append((float(q[0]), float(q[1]), float(q[2]), float(q[3])))
        if self.chainage_origin_m is None:
            self.chainage_origin_m = float(math.floor(chainage_m))
        self._ts.append(float(timestamp_s))
        self._ch.append(float(chainage_m))

    def add_scan_line(self, line: ScanLine) -> None:
        """One LiDAR rotation; its timestamp must not be before the previous line's."""
        if not math.isfinite(line.timestamp_s):
            raise ValueError(f"scan line timestamp {line.timestamp_s} is not finite")
        if line.timestamp_s < self._last_line_t:
            raise ValueError(
                f"scan line time goes backwards: line at t={line.timestamp_s!r} s arrived after "
                f"one at t={self._last_line_t!r} s"
            )
        _, t_last = _beam_times(line, self.params)
        self._last_line_t = line.timestamp_s
        self._pending.append((line, t_last if self.params.deskew else line.timestamp_s))

    def drain(self, *, final: bool = False) -> PointCloud:
        """Points of the covered pending lines (in arrival order), as :func:`assemble` gives them.

        final: also assemble lines the odometry does not fully cover (end of the stream); their
        uncovered beams are dropped and counted, as in :func:`assemble`.
        """
        origin = self.chainage_origin_m if self.chainage_origin_m is not None else 0.0
        if not self._ts:
            if final and self._pending:
                # No odometry ever came: nothing can be placed, but say what was lost.
                lost = [line for line, _ in self._pending]
                self._pending.clear()
                beams = _flatten(lost, self._next_line, self.params)
                self._next_line += len(lost)
                stats = _classify(beams, None, self.params, len(lost))[1]
                self.stats = self.stats + stats
                _log_drops(stats)
            return PointCloud(np.empty((0, 3), np.float32), {}, np.array([origin, 0.0, 0.0]))
        t_end = self._ts[-1]
        batch: list[ScanLine] = []
        while self._pending and (final or self._pending[0][1] <= t_end):
            batch.append(self._pending.popleft()[0])
        odo = _odometry_arrays(
            Odometry(
                np.asarray(self._ts),
                np.asarray(self._ch),
                np.asarray(self._q) if self._has_attitude else None,
            )
        )
        beams = _flatten(batch, self._next_line, self.params)
        result = _place(beams, odo, self.params, origin, len(batch))
        self._next_line += len(batch)
        self.stats = self.stats + result.stats
        if result.stats.n_outside_odometry:
            _log_drops(result.stats)
        self._prune()
        return result.cloud

    def _prune(self) -> None:
        """Forget odometry no future beam can need, keeping the sample just before that time."""
        if self._pending:
            t_needed = self._pending[0][0].timestamp_s
        elif math.isfinite(self._last_line_t):
            t_needed = self._last_line_t  # later lines cannot start before the last one
        else:
            return
        j = int(np.searchsorted(np.asarray(self._ts), t_needed, side="right")) - 1
        if j > 0:
            del self._ts[:j], self._ch[:j]
            if self._q:
                del self._q[:j]
