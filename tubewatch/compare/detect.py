"""Change detection both ways, with a level of detection and occlusion awareness.

Two measures per point, in the reference frame after registration:

* the deviation: signed point-to-plane distance to the other scan's nearest local plane (the seed
  paper's Eq. 3, signed rather than squared), which is what the viewer colours and anomalies
  report;
* the decision: a point has *changed* where it lies in space the other scan observed as empty.
  The 2D LiDAR's rays lie in the cross-section plane and start on the sensor's axis; each scan
  keeps a range image over (x, beam angle). Surface A at range r is new to scan B if B's rays
  through the same (x, angle) window reached beyond r + tol. If B's rays stopped short of r, B
  could not see there (occlusion, a shadow that moved with an object) and nothing is reported; if
  B has no rays there (range, field of view), nothing is reported either.

tol is the larger of the user's threshold and the level of detection of M3C2 (Lague et al. 2013):
LoD95 = 1.96 * (sqrt(s1^2 / n1 + s2^2 / n2) + reg), with s, n the spread and count of each scan's
local sample and reg the registration error. Testing voxel centroids rather than single points is
what keeps a 20 mm threshold clear of 10 mm sensor noise.

Comparison -> reference finds what appeared or moved in; reference -> comparison what went
missing or moved out.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict
from scipy.spatial import cKDTree

from tubewatch.compare.voxel import VoxelMap, build_voxel_map, fit_planes, pack_keys, voxel_coords


class DetectionParams(BaseModel):
    """Change-detection settings; lengths in metres, angles in degrees."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    threshold_m: float = 0.02
    """The user's change threshold (the seed paper's 20 mm)."""
    voxel_size_m: float = 0.03
    """Size of the local samples whose centroids are tested."""
    plane_voxel_m: float = 0.05
    """Voxels of the plane map used for the point-to-plane deviation."""
    support_radius_m: float = 0.30
    """Deviations are measured to planes within this distance; farther points get NaN."""
    range_bin_x_m: float = 0.01
    range_bin_angle_deg: float = 0.25
    x_tolerance_m: float = 0.003
    """Along-track alignment tolerance: a change must survive this shift of the query."""
    x_tolerance_unfixed_m: float = 0.05
    """The tolerance when registration could not fix x (the encoder's error, centimetres)."""
    x_margin_m: float = 0.003
    """The other scan's lines closer than this to the query along x are passed over."""
    max_line_gap_m: float = 0.10
    """The other scan's lines bracketing a query along x must lie within this distance."""
    window_angle_deg: float = 0.5
    min_free_fraction: float = 0.8
    """Share of the other scan's rays through the window that must pass beyond the surface."""
    min_ray_returns: int = 3
    min_voxel_points: int = 3
    lod_z: float = 1.96
    """z-score of the level of detection (1.96: 95 %)."""


@dataclass(frozen=True, eq=False)
class DirectionResult:
    """Per-point outcome of one direction (points of scan A tested against scan B).

    deviation_m: (N,) float32 signed distance to B's nearest plane, NaN without support.
    changed: (N,) bool, in space B observed as empty.
    visible_in_other: (N,) bool, B had rays through the point's window that reached it.
    lod_m: (N,) float32, the tolerance used (max of threshold and LoD95).
    """

    deviation_m: NDArray[np.float32]
    changed: NDArray[np.bool_]
    visible_in_other: NDArray[np.bool_]
    lod_m: NDArray[np.float32]


@dataclass(frozen=True, eq=False)
class ChangeResult:
    """Both directions. ``comparison`` holds the comparison points (aligned into the reference
    frame) tested against the reference; ``reference`` the reverse."""

    comparison: DirectionResult
    reference: DirectionResult
    noise_sigma_m: float
    registration_error_m: float


@dataclass(frozen=True, eq=False)
class RangeImage:
    """Per (x-bin, angle-bin) ray statistics of one scan about the sensor axis.

    prev_x / next_x: (X, A) int32, the nearest x-bin at or before / at or after with returns in
    that angle bin (-1 / X when none): the scan lines that bracket a query along x.
    """

    counts: NDArray[np.int32]
    mean_range_m: NDArray[np.float32]
    mean_x_m: NDArray[np.float32]
    prev_x: NDArray[np.int32]
    next_x: NDArray[np.int32]
    x0_m: float
    bin_x_m: float
    bin_angle_rad: float


def polar(points: NDArray[np.floating], axis_yz: tuple[float, float]) -> tuple[NDArray, NDArray]:
    """Beam angle (rad, in [-pi, pi)) and in-plane range (m) of points (N, 3) about the axis."""
    dy = points[:, 1] - axis_yz[0]
    dz = points[:, 2] - axis_yz[1]
    return np.arctan2(dz, dy), np.hypot(dy, dz)


def build_range_image(
    points: NDArray[np.floating],
    axis_yz: tuple[float, float],
    params: DetectionParams,
    x0_m: float,
    x1_m: float,
) -> RangeImage:
    bx = params.range_bin_x_m
    ba = np.deg2rad(params.range_bin_angle_deg)
    n_x = int(np.ceil((x1_m - x0_m) / bx)) + 1
    n_a = int(np.ceil(2 * np.pi / ba))
    theta, rng = polar(points, axis_yz)
    ix = np.floor((points[:, 0] - x0_m) / bx).astype(np.int64)
    ia = np.floor((theta + np.pi) / ba).astype(np.int64) % n_a
    ok = (ix >= 0) & (ix < n_x)
    flat = ix[ok] * n_a + ia[ok]
    counts = np.bincount(flat, minlength=n_x * n_a).reshape(n_x, n_a)
    sums = np.bincount(flat, weights=rng[ok], minlength=n_x * n_a).reshape(n_x, n_a)
    mean = np.where(counts > 0, sums / np.maximum(counts, 1), np.nan).astype(np.float32)
    xs = np.bincount(flat, weights=points[ok, 0], minlength=n_x * n_a).reshape(n_x, n_a)
    mean_x = np.where(counts > 0, xs / np.maximum(counts, 1), np.nan).astype(np.float32)
    rows = np.arange(n_x, dtype=np.int32)[:, None]
    has = counts > 0
    prev_x = np.maximum.accumulate(np.where(has, rows, -1), axis=0).astype(np.int32)
    next_x = np.minimum.accumulate(np.where(has, rows, n_x)[::-1], axis=0)[::-1].astype(np.int32)
    return RangeImage(counts.astype(np.int32), mean, mean_x, prev_x, next_x, x0_m, bx, ba)


def _free_space_test(
    centroids: NDArray[np.float64],
    tol_m: NDArray[np.float64],
    image: RangeImage,
    axis_yz: tuple[float, float],
    params: DetectionParams,
) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """(changed, visible) per centroid: did the other scan's rays pass beyond it?

    The other scan samples x only on its scan lines. A surface is new to it only if its lines
    on *both* sides along x (the nearest before, and the nearest after, within
    ``max_line_gap_m``) passed beyond the surface: one line alone cannot tell a new object from
    the edge of an old one that registration placed a few millimetres off.
    """
    theta, rng = polar(centroids, axis_yz)
    n_x, n_a = image.counts.shape
    ix = np.floor((centroids[:, 0] - image.x0_m) / image.bin_x_m).astype(np.int64)
    ia = np.floor((theta + np.pi) / image.bin_angle_rad).astype(np.int64)
    inside = (ix >= 1) & (ix < n_x - 1)
    ix = np.clip(ix, 1, n_x - 2)
    wa = max(1, int(round(np.deg2rad(params.window_angle_deg) / image.bin_angle_rad)))
    gap = int(np.ceil(params.max_line_gap_m / image.bin_x_m))
    side_through = np.zeros((2, len(centroids)))
    side_total = np.zeros((2, len(centroids)))
    reach = np.zeros(len(centroids))
    total_all = np.zeros(len(centroids))
    qx = centroids[:, 0]
    for da in range(-wa, wa + 1):
        ja = (ia + da) % n_a
        # Left: the nearest line before the query along x; right: the nearest after it. A line
        # in the query's own bin is on whichever side its mean x says.
        # Lines within ``x_margin_m`` of the query are passed over: a residual misalignment of
        # that size could put them on either side of an edge.
        own = image.counts[ix, ja] > 0
        own_x = image.mean_x_m[ix, ja]
        own_left = own & (own_x <= qx - params.x_margin_m)
        own_right = own & (own_x >= qx + params.x_margin_m)
        left = np.where(own_left, ix, image.prev_x[ix - 1, ja])
        right = np.where(own_right, ix, image.next_x[ix + 1, ja])
        left_x = image.mean_x_m[np.clip(left, 0, n_x - 1), ja]
        left = np.where(
            left_x > qx - params.x_margin_m, image.prev_x[np.maximum(left - 1, 0), ja], left
        )
        right_x = image.mean_x_m[np.clip(right, 0, n_x - 1), ja]
        right = np.where(
            right_x < qx + params.x_margin_m,
            image.next_x[np.minimum(right + 1, n_x - 1), ja],
            right,
        )
        for side, jx in enumerate((left, right)):
            valid = inside & (jx >= 0) & (jx < n_x) & (np.abs(jx - ix) <= gap)
            jxc = np.clip(jx, 0, n_x - 1)
            c = np.where(valid, image.counts[jxc, ja], 0).astype(np.float64)
            m = image.mean_range_m[jxc, ja].astype(np.float64)
            side_total[side] += c
            side_through[side] += np.where(c > 0, np.where(m > rng + tol_m, c, 0.0), 0.0)
            reach += np.where(c > 0, np.where(m > rng - tol_m, c, 0.0), 0.0)
            total_all += c
    enough = (side_total >= params.min_ray_returns).all(axis=0)
    frac_ok = (side_through >= params.min_free_fraction * np.maximum(side_total, 1)).all(axis=0)
    changed = np.asarray(enough & frac_ok)
    visible = np.asarray(enough & (reach >= 0.5 * np.maximum(total_all, 1)))
    return changed, visible


def _noise_sigma(vmap: VoxelMap) -> float:
    """Robust sensor noise: the median spread of well-filled voxels along their normal."""
    planes = fit_planes(vmap, min_points=4)
    sel = planes.well_defined & (vmap.counts >= 10)
    if not sel.any():
        return 0.01
    return float(np.median(planes.sigma_m[sel]))


def _deviation_to_planes(
    points: NDArray[np.float64], own: VoxelMap, other: VoxelMap, params: DetectionParams
) -> NDArray[np.float32]:
    """Signed distance of each point (N, 3) to the nearest plane of ``other``'s plane map.

    The plane is chosen once per voxel of ``own`` (the points' own small voxels): the other
    map's voxel at the same place when it holds a plane (most of a tube), else the nearest plane
    centre within ``support_radius_m`` (what changed). Every point is then projected on its
    voxel's plane: full resolution at the cost of a per-voxel choice.
    """
    planes = fit_planes(other, min_points=4)
    usable = np.flatnonzero(planes.well_defined)
    if len(usable) == 0:
        return np.full(len(points), np.nan, np.float32)
    here = other.lookup(pack_keys(voxel_coords(own.means, other.size_m)))
    vox_plane = np.where(here >= 0, here, 0)
    found = (here >= 0) & planes.well_defined[vox_plane]
    rest = np.flatnonzero(~found)
    if len(rest):
        tree = cKDTree(planes.centres[usable])
        dist, nearest = tree.query(
            own.means[rest], k=1, distance_upper_bound=params.support_radius_m, workers=2
        )
        hit = np.isfinite(dist)
        vox_plane[rest[hit]] = usable[nearest[hit]]
        found[rest[hit]] = True
    per_point_plane = vox_plane[own.point_voxel]
    n = planes.normals[per_point_plane]
    mu = planes.centres[per_point_plane]
    d = np.einsum("ij,ij->i", n, points - mu)
    return np.where(found[own.point_voxel], d, np.nan).astype(np.float32)


def detect_direction(
    points_a: NDArray[np.float64],
    vmap_b_planes: VoxelMap,
    image_b: RangeImage,
    axis_b_yz: tuple[float, float],
    sigma_a: float,
    sigma_b: float,
    registration_error_m: float,
    params: DetectionParams,
) -> DirectionResult:
    """Test the points of scan A (N, 3, reference frame) against scan B."""
    vox_a = build_voxel_map(points_a, params.voxel_size_m, with_covariance=False)
    centroids = vox_a.means
    n_a = vox_a.counts.astype(np.float64)
    # B's sample along a ray window: about one return per angle bin per line in the window.
    n_b = max(params.min_ray_returns, 1)
    lod = params.lod_z * (np.sqrt(sigma_a**2 / n_a + sigma_b**2 / n_b) + registration_error_m)
    tol = np.maximum(params.threshold_m, lod)
    changed_v, visible_v = _free_space_test(centroids, tol, image_b, axis_b_yz, params)
    changed_v &= vox_a.counts >= params.min_voxel_points
    # Along the axis the alignment is known to a few millimetres only (fixtures' ends are
    # sampled by discrete lines). A change must persist when the query slides by that much
    # either way, or it is the sliver an edge leaves under a small misalignment.
    for shift in (params.x_tolerance_m, -params.x_tolerance_m):
        cand = np.flatnonzero(changed_v)
        if len(cand) == 0 or shift == 0.0:
            break
        moved = centroids[cand] + np.array([shift, 0.0, 0.0])
        still, _ = _free_space_test(moved, tol[cand], image_b, axis_b_yz, params)
        changed_v[cand[~still]] = False
    deviation = _deviation_to_planes(points_a, vox_a, vmap_b_planes, params)
    return DirectionResult(
        deviation_m=deviation,
        changed=changed_v[vox_a.point_voxel],
        visible_in_other=visible_v[vox_a.point_voxel],
        lod_m=tol[vox_a.point_voxel].astype(np.float32),
    )


def detect_changes(
    reference_points: NDArray[np.floating],
    comparison_points: NDArray[np.floating],
    params: DetectionParams = DetectionParams(),
    *,
    reference_axis_yz: tuple[float, float],
    comparison_axis_yz: tuple[float, float],
    registration_error_m: float = 0.0,
    reference_planes: VoxelMap | None = None,
) -> ChangeResult:
    """Both-way change detection.

    reference_points: (N, 3) metres, reference-local frame.
    comparison_points: (M, 3) metres, already aligned into the reference-local frame.
    reference_axis_yz, comparison_axis_yz: each scanner's axis (y, z) in the reference frame.
    registration_error_m: the alignment's error on stable structure (enters the LoD).
    reference_planes: the reference's voxel map at ``plane_voxel_m`` with covariances, if the
        caller has it (the pipeline shares it with registration).
    """
    ref = np.asarray(reference_points, dtype=np.float64)
    cmp = np.asarray(comparison_points, dtype=np.float64)
    axis_ref, axis_cmp = reference_axis_yz, comparison_axis_yz
    x0 = float(min(ref[:, 0].min(), cmp[:, 0].min())) - 0.05
    x1 = float(max(ref[:, 0].max(), cmp[:, 0].max())) + 0.05
    planes_ref = reference_planes or build_voxel_map(
        ref, params.plane_voxel_m, with_covariance=True
    )
    planes_cmp = build_voxel_map(cmp, params.plane_voxel_m, with_covariance=True)
    sigma_ref = _noise_sigma(planes_ref)
    sigma_cmp = _noise_sigma(planes_cmp)
    image_ref = build_range_image(ref, axis_ref, params, x0, x1)
    image_cmp = build_range_image(cmp, axis_cmp, params, x0, x1)
    appeared = detect_direction(
        cmp, planes_ref, image_ref, axis_ref, sigma_cmp, sigma_ref, registration_error_m, params
    )
    missing = detect_direction(
        ref, planes_cmp, image_cmp, axis_cmp, sigma_ref, sigma_cmp, registration_error_m, params
    )
    return ChangeResult(
        comparison=appeared,
        reference=missing,
        noise_sigma_m=float(max(sigma_ref, sigma_cmp)),
        registration_error_m=registration_error_m,
    )
