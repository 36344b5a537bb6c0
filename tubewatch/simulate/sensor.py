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
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, Field, model_validator

from tubewatch.scan.assemble import AssembleParams, MountParams
from tubewatch.scan.types import Odometry, PointCloud, ProgressFn, ScanLine, no_progress
from tubewatch.simulate.mover import MoverParams, TrueTrajectory, make_odometry, make_trajectory
from tubewatch.simulate.scenes import Change, Part, SceneParams, apply_changes, scene_parts

if TYPE_CHECKING:  # Open3D is imported inside the function that ray-casts
    import open3d as o3d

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
    range_noise_per_m: float = Field(0.0, ge=0.0)
    """Growth of the range noise with range: sigma(r) = range_noise_m + range_noise_per_m * r."""
    incidence_noise: float = Field(0.0, ge=0.0)
    """Growth with incidence: sigma *= 1 + incidence_noise * (1 / cos(incidence) - 1)."""
    beam_divergence_mrad: float = Field(0.0, ge=0.0, le=50.0)
    """Full divergence of a beam. Above 0 each beam is cast as five rays over its footprint;
    at a depth edge their echoes mix into one range between the surfaces (a mixed pixel)."""
    mixed_pixel_max_m: float = Field(1.0, gt=0.0)
    """Echoes of one beam closer together than this merge into one range; farther apart, the
    stronger group is reported."""
    dark_reflectivity: float = Field(0.0, ge=0.0, le=1.0)
    """Surfaces less reflective than this return nothing (black cables, wet soot)."""
    dropped_line_fraction: float = Field(0.0, ge=0.0, lt=1.0)
    """Share of rotations lost whole (a dropped packet), at random."""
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
        part: NDArray[np.int32] = flat[offsets[line] + beam.astype(np.int64)]
        return part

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
        if sensor.beam_divergence_mrad > 0.0:
            r, hit_part, cos_inc = _cast_divergent(
                raycaster, origin, direction, traj, t, sensor, gid_to_part, reflectivity, rng
            )
        else:
            rays = np.concatenate([origin, direction], axis=1).astype(np.float32)
            hit = raycaster.cast_rays(o3d.core.Tensor.from_numpy(rays))
            t_hit = hit["t_hit"].numpy().astype(np.float64)
            gid = hit["geometry_ids"].numpy().astype(np.int64)
            hit_part = gid_to_part[np.where(gid < len(gid_to_part) - 1, gid, len(gid_to_part) - 1)]
            cos_inc = np.abs(np.einsum("ij,ij->i", hit["primitive_normals"].numpy(), direction))
            if sensor.dark_reflectivity > 0.0:
                dark = (hit_part >= 0) & (reflectivity[hit_part] < sensor.dark_reflectivity)
                t_hit = np.where(dark, np.inf, t_hit)
            r = t_hit
        if sensor.range_noise_m or sensor.range_noise_per_m:
            r = r + rng.normal(0.0, 1.0, size=len(r)) * _noise_sigma(sensor, r, cos_inc)
        # A real scanner reports nothing (inf) beyond its range; NaN for a random dropout.
        r = np.where(np.isfinite(r) & (r <= sensor.max_range_m), r, np.inf)
        if sensor.dropout_fraction:
            r = np.where(rng.random(len(r)) < sensor.dropout_fraction, np.nan, r)
        ranges[a:b] = r.reshape(b - a, K)
        intensity[a:b] = np.where(hit_part >= 0, reflectivity[hit_part] * cos_inc, 0.0).reshape(
            b - a, K
        )
        labels[a:b] = hit_part.reshape(b - a, K)
        on_progress(b / max(n_lines, 1), "simulate")

    inc, t_inc = sensor.angle_increment_rad, 1.0 / sensor.pulse_rate_hz
    kept = np.arange(n_lines)
    if sensor.dropped_line_fraction:
        kept = kept[rng.random(n_lines) >= sensor.dropped_line_fraction]
    lines = [
        ScanLine(float(line_t[k]), sensor.angle_min_rad, inc, ranges[k], intensity[k], t_inc)
        for k in kept
    ]
    labels = labels[kept]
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


def _noise_sigma(
    sensor: SensorParams, r: NDArray[np.float64], cos_inc: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Per-beam range noise: grows with range and with incidence (a grazing beam's footprint
    spreads along the surface)."""
    rr = np.where(np.isfinite(r), r, 0.0)
    sigma = sensor.range_noise_m + sensor.range_noise_per_m * rr
    if sensor.incidence_noise:
        c = np.clip(np.nan_to_num(cos_inc, nan=1.0), 0.05, 1.0)
        sigma = sigma * (1.0 + sensor.incidence_noise * (1.0 / c - 1.0))
    return np.asarray(sigma, dtype=np.float64)


# Sub-rays of a divergent beam: its centre and four points on half its footprint's radius,
# two in the scan plane and two across it.
_SUB_RAYS = np.array([(0.0, 0.0), (0.5, 0.0), (-0.5, 0.0), (0.0, 0.5), (0.0, -0.5)])


def _cast_divergent(
    raycaster: o3d.t.geometry.RaycastingScene,
    origin: NDArray[np.float64],
    direction: NDArray[np.float64],
    traj: TrueTrajectory,
    t: NDArray[np.float64],
    sensor: SensorParams,
    gid_to_part: NDArray[np.int32],
    reflectivity: NDArray[np.float32],
    rng: np.random.Generator,
) -> tuple[NDArray[np.float64], NDArray[np.int32], NDArray[np.float64]]:
    """Range, part and incidence cosine of each beam cast as five rays over its footprint.

    Each ray's echo weighs reflectivity * cos(incidence) / range^2; echoes within
    ``mixed_pixel_max_m`` of each other merge into their weighted mean range (at a depth edge, a
    point between the two surfaces: a mixed pixel); farther apart, the stronger group wins.
    """
    import open3d as o3d

    half = 0.5e-3 * sensor.beam_divergence_mrad
    # The scan plane's normal (the sensor's x) through the true mount, body frame.
    across = traj.T_body_sensor_true[:3, 0]
    in_plane = np.cross(across, direction)
    in_plane /= np.linalg.norm(in_plane, axis=1, keepdims=True)
    n = len(direction)
    t_sub = np.empty((n, len(_SUB_RAYS)))
    part_sub = np.empty((n, len(_SUB_RAYS)), dtype=np.int32)
    cos_sub = np.empty((n, len(_SUB_RAYS)))
    for j, (u, v) in enumerate(_SUB_RAYS):
        d = direction + half * (u * in_plane + v * across[None, :])
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        rays = np.concatenate([origin, d], axis=1).astype(np.float32)
        hit = raycaster.cast_rays(o3d.core.Tensor.from_numpy(rays))
        t_sub[:, j] = hit["t_hit"].numpy()
        gid = hit["geometry_ids"].numpy().astype(np.int64)
        part_sub[:, j] = gid_to_part[
            np.where(gid < len(gid_to_part) - 1, gid, len(gid_to_part) - 1)
        ]
        cos_sub[:, j] = np.abs(np.einsum("ij,ij->i", hit["primitive_normals"].numpy(), d))
    hit_any = np.isfinite(t_sub) & (part_sub >= 0)
    refl = np.where(hit_any, reflectivity[np.where(part_sub >= 0, part_sub, -1)], 0.0)
    refl = np.where(refl < sensor.dark_reflectivity, 0.0, refl)
    w = np.where(
        hit_any, refl * cos_sub / np.maximum(np.where(hit_any, t_sub, 1.0), 0.05) ** 2, 0.0
    )
    tt = np.where(w > 0, t_sub, np.nan)
    t_min = np.nanmin(np.where(w > 0, tt, np.inf), axis=1)
    near = (w > 0) & (tt <= t_min[:, None] + sensor.mixed_pixel_max_m)
    far = (w > 0) & ~near
    w_near, w_far = (w * near).sum(axis=1), (w * far).sum(axis=1)
    use = np.where((w_far > w_near)[:, None], far, near)
    wu = w * use
    total = wu.sum(axis=1)
    r = np.where(total > 0, (wu * np.nan_to_num(tt)).sum(axis=1) / np.maximum(total, 1e-30), np.inf)
    strongest = np.argmax(wu, axis=1)
    rows = np.arange(n)
    part = np.where(total > 0, part_sub[rows, strongest], -1).astype(np.int32)
    cos_inc = np.where(total > 0, cos_sub[rows, strongest], 1.0)
    return r, part, cos_inc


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
