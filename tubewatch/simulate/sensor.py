"""The 2D LiDAR of the seed paper on the mover, ray-cast with Open3D: one run -> scan lines.

Sensor (paper, Sec. 3.1): 75 kHz pulses, rotation 20 or 40 Hz (3750 or 1875 beams per turn),
field of view 180 degrees, range 0.05-10 m. Beam i of a line points at angle_min + i * increment
from the sensor's +y towards +z and fires at timestamp + i / pulse rate; the field of view is
centred on the sensor's +z.

Default mount: a mast 1.5 m above the body origin (the floor / the tube bottom), rolled 180
degrees so the sensor's +z looks *down*. The 180-degree view then sweeps right wall, floor,
guideway and left wall (below 1.5 m): the floor objects of the paper's experiment and a foreign
object on the guideway are seen, the ceiling is not. Pass fov_deg=360 to see everything. The
mover's own body is not modelled (it would hide part of the guideway under the mast).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, Field, model_validator

from tubewatch.scan.assemble import AssembleParams, MountParams
from tubewatch.scan.types import Odometry, PointCloud, ProgressFn, ScanLine, no_progress
from tubewatch.simulate.mover import MoverParams, TrueTrajectory, make_odometry, make_trajectory
from tubewatch.simulate.scenes import Change, Part, SceneParams, apply_changes, scene_parts

DEFAULT_MOUNT = MountParams(translation_m=(0.0, 0.0, 1.5), rpy_deg=(180.0, 0.0, 0.0))


class SensorParams(BaseModel, frozen=True):
    """The 2D LiDAR and where it sits on the mover (the *nominal* mount, known to assembly)."""

    rotation_hz: float = Field(20.0, gt=0.0)
    pulse_rate_hz: float = Field(75_000.0, gt=0.0)
    fov_deg: float = Field(180.0, gt=0.0, le=360.0)
    min_range_m: float = Field(0.05, ge=0.0)
    max_range_m: float = Field(10.0, gt=0.0)
    range_noise_m: float = Field(0.010, ge=0.0)
    """Standard deviation of the Gaussian range noise."""
    dropout_fraction: float = Field(0.0, ge=0.0, lt=1.0)
    """Share of beams that return nothing (NaN), at random."""
    mount: MountParams = DEFAULT_MOUNT

    @model_validator(mode="after")
    def _whole_beams(self) -> SensorParams:
        per_turn = self.pulse_rate_hz / self.rotation_hz
        if abs(per_turn - round(per_turn)) > 1e-6 or per_turn < 4:
            raise ValueError(
                f"pulse_rate_hz / rotation_hz must be a whole number of beams, got {per_turn}"
            )
        if self.min_range_m >= self.max_range_m:
            raise ValueError("min_range_m must be below max_range_m")
        return self

    @property
    def beams_per_turn(self) -> int:
        """3750 at 20 Hz, 1875 at 40 Hz (75 kHz)."""
        return round(self.pulse_rate_hz / self.rotation_hz)

    @property
    def beams_per_line(self) -> int:
        """Beams inside the field of view."""
        return min(self.beams_per_turn, max(1, round(self.beams_per_turn * self.fov_deg / 360.0)))

    @property
    def angle_increment_rad(self) -> float:
        return 2.0 * math.pi / self.beams_per_turn

    @property
    def angle_min_rad(self) -> float:
        """Start of the field of view, which is centred on the sensor's +z."""
        return math.pi / 2 - 0.5 * (self.beams_per_line - 1) * self.angle_increment_rad

    def assemble_params(self, *, deskew: bool = True) -> AssembleParams:
        """The assembly parameters matching this sensor (nominal mount, ranges, pulse rate)."""
        return AssembleParams(
            mount=self.mount,
            min_range_m=self.min_range_m,
            max_range_m=self.max_range_m,
            pulse_rate_hz=self.pulse_rate_hz,
            deskew=deskew,
        )


@dataclass(frozen=True, eq=False)
class SimulatedRun:
    """One simulated run: what the mover emits, and the truth behind it.

    lines: one ScanLine per rotation; odometry: reported samples (errors applied);
    true_poses: the true motion and mount; parts: the scene as scanned in this run;
    labels: per line, (K,) int32 index into ``parts`` of the part each beam hit (-1: nothing).
    """

    lines: list[ScanLine]
    odometry: Odometry
    true_poses: TrueTrajectory
    parts: tuple[Part, ...]
    labels: list[NDArray[np.int32]]
    scene: SceneParams
    sensor: SensorParams
    mover: MoverParams
    seed: int

    def part_index(self, name: str) -> int:
        """Index of a part in ``parts`` (ValueError if absent in this run)."""
        for i, p in enumerate(self.parts):
            if p.name == name:
                return i
        raise ValueError(f"part {name!r} is not in this run's scene")

    def point_labels(self, cloud: PointCloud) -> NDArray[np.int32]:
        """(N,) part index of each point of a cloud assembled from this run's lines.

        Uses the cloud's "line" and "timestamp_s" fields to find each point's beam.
        """
        line = np.asarray(cloud.fields["line"], dtype=np.int64)
        t0 = np.array([ln.timestamp_s for ln in self.lines])
        beam = np.rint(
            (np.asarray(cloud.fields["timestamp_s"]) - t0[line]) * self.sensor.pulse_rate_hz
        )
        offsets = np.cumsum([0] + [len(lb) for lb in self.labels[:-1]])
        flat = np.concatenate(self.labels) if self.labels else np.empty(0, np.int32)
        return flat[offsets[line] + beam.astype(np.int64)]

    def affine_scene_to_cloud(self, chainage_origin_m: float) -> NDArray[np.float64]:
        """(4, 4) affine map from scene coordinates to this run's assembled cloud (local to
        chainage_origin_m): exact for a level mover (no attitude wobble), see module mover."""
        return _affine_scene_to_cloud(self.true_poses, chainage_origin_m)


def _affine_scene_to_cloud(traj: TrueTrajectory, origin_m: float) -> NDArray[np.float64]:
    # A hit p lies in the true scan plane (normal n through the sensor at body x = s), so
    # s(p) = n . (p - t) / n_x, linear in p. Assembly places it at the reported chainage of s
    # plus the nominal mount applied to the sensor coordinates: R_nom R_true^T = Rz(-yaw error).
    T_nom, T_true = traj.T_body_sensor_nominal, traj.T_body_sensor_true
    t = T_nom[:3, 3]
    n = T_true[:3, :3] @ np.array([1.0, 0.0, 0.0])
    if abs(n[0]) < 1e-6:
        raise ValueError("the scan plane contains the direction of travel: no cloud can be built")
    R_err = T_nom[:3, :3] @ T_true[:3, :3].T
    m = traj.mover
    k = 1.0 + m.encoder_scale_error

    def assembled(p: NDArray[np.float64]) -> NDArray[np.float64]:
        s = float(n @ (p - t) / n[0])
        # reported = start + offset + (1 + scale) * travelled, travelled = |s - start_m|.
        reported = traj.scene_chainage_m + m.start_m + m.start_offset_m + k * (s - m.start_m)
        out = R_err @ (p - t - np.array([s, 0.0, 0.0])) + t
        out[0] += reported - origin_m
        return np.asarray(out, dtype=np.float64)

    zero = assembled(np.zeros(3))
    A = np.eye(4)
    A[:3, 3] = zero
    for i in range(3):
        A[:3, i] = assembled(np.eye(3)[i]) - zero
    return A


def simulate_run(
    scene: SceneParams,
    sensor: SensorParams,
    mover: MoverParams,
    seed: int = 0,
    on_progress: ProgressFn = no_progress,
    *,
    changes: Sequence[Change] = (),
) -> SimulatedRun:
    """Simulate one run of the mover through ``scene`` (with ``changes`` applied).

    Returns the scan lines (ranges float32 metres, NaN/inf where nothing returns, intensities
    float32 in [0, 1]), the odometry at mover.odometry_rate_hz with the mover's errors, the true
    trajectory and per-beam part labels. Deterministic for a given seed.
    """
    import open3d as o3d  # the engine stays inside the function that uses it

    rng = np.random.default_rng(seed)
    parts = tuple(apply_changes(scene_parts(scene), changes))
    traj = make_trajectory(mover, scene.chainage_m, scene.length_m, sensor.mount.as_matrix(), rng)

    raycaster = o3d.t.geometry.RaycastingScene()
    geometry_part: dict[int, int] = {}
    for i, part in enumerate(parts):
        vertices, triangles = part.mesh()
        gid = raycaster.add_triangles(
            o3d.core.Tensor.from_numpy(vertices.astype(np.float32)),
            o3d.core.Tensor.from_numpy(triangles.astype(np.uint32)),
        )
        geometry_part[int(gid)] = i
    gid_to_part = np.full(max(geometry_part) + 2, -1, dtype=np.int32)
    for gid, i in geometry_part.items():
        gid_to_part[gid] = i
    reflectivity = np.array([p.reflectivity for p in parts] + [0.0], dtype=np.float32)

    n_lines = int(math.floor(traj.duration_s * sensor.rotation_hz + 1e-9))
    K = sensor.beams_per_line
    line_t = mover.start_time_s + np.arange(n_lines) / sensor.rotation_hz
    beam_dt = np.arange(K) / sensor.pulse_rate_hz
    angle = sensor.angle_min_rad + np.arange(K) * sensor.angle_increment_rad
    # Beam directions in the body frame through the *true* mount: (K, 3).
    R_bs, t_bs = traj.T_body_sensor_true[:3, :3], traj.T_body_sensor_true[:3, 3]
    d_body = np.cos(angle)[:, None] * R_bs[:, 1] + np.sin(angle)[:, None] * R_bs[:, 2]

    ranges = np.empty((n_lines, K), dtype=np.float32)
    intensity = np.empty((n_lines, K), dtype=np.float32)
    labels = np.empty((n_lines, K), dtype=np.int32)
    chunk = max(1, (1 << 17) // K)
    for a in range(0, n_lines, chunk):
        b = min(a + chunk, n_lines)
        t = (line_t[a:b, None] + beam_dt[None, :]).reshape(-1)
        origin, direction = _rays(traj, t, d_body, t_bs, b - a)
        rays = np.concatenate([origin, direction], axis=1).astype(np.float32)
        hit = raycaster.cast_rays(o3d.core.Tensor.from_numpy(rays))
        t_hit = hit["t_hit"].numpy().astype(np.float64)
        gid = hit["geometry_ids"].numpy().astype(np.int64)
        hit_part = gid_to_part[np.where(gid < len(gid_to_part) - 1, gid, len(gid_to_part) - 1)]
        cos_inc = np.abs(np.einsum("ij,ij->i", hit["primitive_normals"].numpy(), direction))
        r = (
            t_hit + rng.normal(0.0, sensor.range_noise_m, size=len(t_hit))
            if sensor.range_noise_m
            else t_hit
        )
        # A real scanner reports nothing (inf) beyond its range; NaN for a random dropout.
        r = np.where(np.isfinite(t_hit) & (r <= sensor.max_range_m), r, np.inf)
        if sensor.dropout_fraction:
            r = np.where(rng.random(len(r)) < sensor.dropout_fraction, np.nan, r)
        ranges[a:b] = r.reshape(b - a, K)
        intensity[a:b] = np.where(hit_part >= 0, reflectivity[hit_part] * cos_inc, 0.0).reshape(
            b - a, K
        )
        labels[a:b] = hit_part.reshape(b - a, K)
        on_progress(b / max(n_lines, 1), "simulate")

    inc, t_inc = sensor.angle_increment_rad, 1.0 / sensor.pulse_rate_hz
    lines = [
        ScanLine(float(line_t[k]), sensor.angle_min_rad, inc, ranges[k], intensity[k], t_inc)
        for k in range(n_lines)
    ]
    last_beam = float(line_t[-1] + beam_dt[-1]) if n_lines else mover.start_time_s
    odometry = make_odometry(traj, mover.start_time_s, last_beam)
    return SimulatedRun(
        lines=lines,
        odometry=odometry,
        true_poses=traj,
        parts=parts,
        labels=list(labels),
        scene=scene,
        sensor=sensor,
        mover=mover,
        seed=seed,
    )


def _rays(
    traj: TrueTrajectory,
    t: NDArray[np.float64],
    d_body: NDArray[np.float64],
    t_bs: NDArray[np.float64],
    n_lines: int,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Ray origins and unit directions (N, 3), scene frame, of beams fired at times t (N,)."""
    x = traj.position_m(t)
    d = np.tile(d_body, (n_lines, 1))
    o = np.tile(t_bs, (len(t), 1))
    if traj.mover.attitude_wobble_deg:
        # Body -> scene rotation R = Ry(pitch) Rx(roll), applied to mount offset and directions.
        roll, pitch = traj.attitude_rpy_rad(t)
        o, d = _roll_pitch(roll, pitch, o), _roll_pitch(roll, pitch, d)
    o[:, 0] += x
    return o, d


def _roll_pitch(
    roll: NDArray[np.float64], pitch: NDArray[np.float64], v: NDArray[np.float64]
) -> NDArray[np.float64]:
    cr, sr, cp, sp = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch)
    x, y, z = v[:, 0], v[:, 1], v[:, 2]
    return np.stack(
        [cp * x + sp * sr * y + sp * cr * z, cr * y - sr * z, -sp * x + cp * sr * y + cp * cr * z],
        axis=1,
    )
