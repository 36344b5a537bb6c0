"""Change detection both ways, with a level of detection and occlusion awareness.

Two measures per point, in the reference frame after registration:

* the deviation: signed point-to-plane distance to the other scan's nearest local plane (the seed
  paper's Eq. 3, signed rather than squared), which is what the viewer colours and anomalies
  report;
* the decision: a point has *changed* where it lies in space the other scan observed as empty
  (:mod:`tubewatch.compare.free_space`), tested on the centroids of small patches. Where the
  other scan could not see (occlusion, a shadow that moved, range, field of view) nothing is
  reported.

The tolerance along the ray is the larger of the user's threshold and the level of detection of
M3C2 (Lague et al. 2013), LoD95 = 1.96 * (sqrt(s1^2 / n1 + s2^2 / n2) + reg), with s, n the
spread and count of each scan's local sample and reg the registration error; plus the local
roughness that is not sensor noise (a depth edge, mixed pixels), which does not average down.
Testing patch centroids rather than single points keeps a 20 mm threshold clear of 10 mm noise.
Along the tube the change must hold over the whole of registration's x bound there. Where the
other scan's lines lie farther apart than the free-space test's gap limit, the limit widens to
its spacing, and what is found there must span that spacing along x or have one of the other
scan's lines pass inside it (:func:`line_gap`; the objects stage applies it to whole groups).

Comparison -> reference finds what appeared or moved in; reference -> comparison what went
missing or moved out.
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import Executor
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict
from scipy.spatial import cKDTree

from tubewatch.compare.free_space import FreeSpaceParams, free_space_test, next_line_x, polar
from tubewatch.compare.scan_model import ScanModel
from tubewatch.compare.voxel import VoxelMap, build_voxel_map, voxel_coords
from tubewatch.scan.types import run_beside

XBound = Callable[[NDArray[np.float64]], NDArray[np.float64]]
"""How far registration's x may be off (metres) at points (K, 3) of the reference frame."""


class DetectionParams(BaseModel):
    """Change-detection settings; lengths in metres."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    threshold_m: float = 0.02
    """The user's change threshold (the seed paper's 20 mm)."""
    voxel_size_m: float = 0.03
    """Size of the local samples whose centroids are tested."""
    plane_voxel_m: float = 0.05
    """Voxels of the plane map used for the point-to-plane deviation."""
    support_radius_m: float = 0.30
    """Deviations are measured to planes within this distance; farther points get NaN."""
    x_tolerance_m: float = 0.003
    """Least along-track bound: a change must hold over shifts of the query up to this, or up
    to registration's x bound there where that is larger."""
    min_voxel_points: int = 3
    lod_z: float = 1.96
    """z-score of the level of detection (1.96: 95 %)."""
    roughness_k: float = 2.0
    """The tolerance grows by this many times the other scan's local spread there that is not
    sensor noise (a depth edge, mixed pixels)."""
    free_space: FreeSpaceParams = FreeSpaceParams()


@dataclass(frozen=True, eq=False)
class DirectionResult:
    """Per-point outcome of one direction (points of scan A tested against scan B).

    deviation_m: (N,) float32 signed distance to B's nearest plane, NaN without support.
    changed: (N,) bool, in space B observed as empty.
    visible_in_other: (N,) bool, B had rays through the point's window that reached it.
    lod_m: (N,) float32, the tolerance used along the ray.
    min_extent_x_m: B's lines were farther apart than ``FreeSpaceParams.max_line_gap_m``, so
    its free space was taken between lines this far apart or more: a change of A narrower
    than this along x may be something that stood between B's lines unseen (0: no such limit)
    unless one of B's lines passed inside it.
    line_after_m: (N,) float32 or None (no limit): B's first line beyond the point along +x,
    beyond the point's along-track bound, plus that bound again (NaN: none). A group whose
    extent along x reaches beyond one of its points' value had a line of B pass through it
    even where registration's x is off by the bound: what B saw there was not this.
    """

    deviation_m: NDArray[np.float32]
    changed: NDArray[np.bool_]
    visible_in_other: NDArray[np.bool_]
    lod_m: NDArray[np.float32]
    min_extent_x_m: float = 0.0
    line_after_m: NDArray[np.float32] | None = None


@dataclass(frozen=True, eq=False)
class ChangeResult:
    """Both directions. ``comparison`` holds the comparison points (aligned into the reference
    frame) tested against the reference; ``reference`` the reverse."""

    comparison: DirectionResult
    reference: DirectionResult
    noise_sigma_m: float
    registration_error_m: float


def tolerance(
    centroids: NDArray[np.float64],
    counts: NDArray[np.floating],
    a: ScanModel,
    b: ScanModel,
    registration_error_m: float,
    params: DetectionParams,
) -> NDArray[np.float64]:
    """The tolerance along the ray (K,) at patch centroids (K, 3) of A with counts (K,)."""
    n_b = max(params.free_space.min_ray_returns, 1)
    sa, sb = a.noise_sigma_m, b.noise_sigma_m
    lod = params.lod_z * (np.sqrt(sa**2 / counts + sb**2 / n_b) + registration_error_m)
    tol = np.maximum(params.threshold_m, lod)
    if params.roughness_k > 0:
        # B's own surface where the query lies: a depth edge or mixed pixels there (a cable
        # before a ceiling) make B's evidence of free space unsure. A's own roughness is not
        # used: a new object is rough against what surrounds it.
        planes_b = b.fitted_planes(min_points=4)
        vox = b.planes.lookup_coords(voxel_coords(centroids, b.planes.size_m))
        local = np.where(vox >= 0, planes_b.sigma_m[np.maximum(vox, 0)], sb)
        tol = tol + params.roughness_k * np.sqrt(np.maximum(local**2 - sb**2, 0.0))
    return np.asarray(tol)


def detect_direction(
    a: ScanModel,
    b: ScanModel,
    x_range: tuple[float, float],
    registration_error_m: float,
    params: DetectionParams,
    x_bound: XBound | None = None,
    side: Executor | None = None,
) -> DirectionResult:
    """Test the points of scan A against scan B (both in the reference frame). ``side``: a
    second thread, on which A's deviations are measured while the free-space test runs here
    (the same values either way)."""
    vox_a = build_voxel_map(a.points, params.voxel_size_m, with_covariance=False)
    centroids = vox_a.means
    tol = tolerance(centroids, vox_a.counts.astype(np.float64), a, b, registration_error_m, params)
    # Along the axis the alignment is known only to its bound (fixtures' ends are sampled by
    # discrete lines): a change must hold over all of it.
    bound = np.full(len(centroids), params.x_tolerance_m)
    if x_bound is not None and len(centroids):
        bound = np.maximum(bound, np.nan_to_num(x_bound(centroids), nan=0.0))
    # An uncertain axis: B's rays near the query's direction may be the ones that saw it.
    _, rng = polar(centroids, b.axis_yz_m)
    extra = params.free_space.axis_sigmas * b.geometry.axis_sigma_m / np.maximum(rng, 0.05)
    image = b.range_image(*x_range, params.free_space)
    # Beside the test, which reads the image and A's patches: the deviation of every point
    # of A (a pass over them, with little memory of its own). Not beside the image's build,
    # the direction's peak of memory.
    deviation_later = run_beside(side, _deviation_to_planes, a.points, vox_a, b, params)
    test, min_extent = line_gap(b, params.free_space)
    changed_v, visible_v = free_space_test(
        centroids, tol, bound, image, test, extra_window_rad=extra
    )
    changed_v &= vox_a.counts >= params.min_voxel_points
    line_after = None
    if min_extent > 0 and len(centroids):
        ahead = centroids.copy()
        ahead[:, 0] += bound
        after_v = next_line_x(ahead, image, test) + bound
        # Per voxel to float32, then to the points: the same values as gathering first, and
        # no (N,) float64 temporary (48 MB a 6 M-point scan).
        line_after = after_v.astype(np.float32)[vox_a.point_voxel]
    del image  # B's range image (0.1 GB on a 6 M-point scan) is not read beyond here
    deviation = deviation_later.result()
    return DirectionResult(
        deviation_m=deviation,
        changed=changed_v[vox_a.point_voxel],
        visible_in_other=visible_v[vox_a.point_voxel],
        lod_m=tol.astype(np.float32)[vox_a.point_voxel],
        min_extent_x_m=min_extent,
        line_after_m=line_after,
    )


SPAN_MARGIN = 0.9
"""A change must span this share of B's line spacing along x where B's lines are sparse: the
spacing as estimated varies by some per cent along a run (speed, encoder scale)."""


def line_gap(b: ScanModel, params: FreeSpaceParams) -> tuple[FreeSpaceParams, float]:
    """The free-space settings for tests against B, and the least x-extent of what they find.

    Where B is a line scan whose lines lie farther apart than ``max_line_gap_m``, B's lines
    bracketing a query may be ``gap_line_spacings`` of its spacings apart, and only changes
    spanning B's spacing count: nothing that wide fits between two of B's lines unseen.
    """
    spacing = b.line_spacing_m
    wide = params.gap_line_spacings * spacing
    if not b.lines.is_line_scan or wide <= params.max_line_gap_m:
        return params, 0.0
    return params.model_copy(update={"max_line_gap_m": wide}), SPAN_MARGIN * spacing


def detect_changes(
    reference: ScanModel,
    comparison: ScanModel,
    params: DetectionParams = DetectionParams(),
    *,
    registration_error_m: float = 0.0,
    x_bound: XBound | None = None,
    side: Executor | None = None,
) -> ChangeResult:
    """Both-way change detection between two scan models in the reference frame (the
    comparison's points already aligned). registration_error_m: the alignment's error on
    stable structure (enters the LoD); x_bound: how far registration's x may be off at points
    of the reference frame (m); side: a second thread (see :func:`detect_direction`)."""
    ref, cmp = reference.points, comparison.points
    x_range = (
        float(min(ref[:, 0].min(), cmp[:, 0].min())) - 0.05,
        float(max(ref[:, 0].max(), cmp[:, 0].max())) + 0.05,
    )
    # One direction after the other: side by side in two threads they were a few per cent
    # faster on a loaded two-core machine and held both directions' range images and patches
    # at once (peak memory 0.15-0.35 GB higher on a 1.9 M-point pair).
    appeared = detect_direction(
        comparison, reference, x_range, registration_error_m, params, x_bound, side
    )
    missing = detect_direction(
        reference, comparison, x_range, registration_error_m, params, x_bound, side
    )
    return ChangeResult(
        comparison=appeared,
        reference=missing,
        noise_sigma_m=float(max(reference.noise_sigma_m, comparison.noise_sigma_m)),
        registration_error_m=registration_error_m,
    )


def _deviation_to_planes(
    points: NDArray[np.float64], own: VoxelMap, b: ScanModel, params: DetectionParams
) -> NDArray[np.float32]:
    """Signed distance of each point (N, 3) to the nearest plane of scan B's plane map.

    The plane is chosen once per voxel of ``own`` (the points' own small voxels): B's plane
    map's voxel at the same place when it holds a plane (most of a tube), else the nearest plane
    centre within ``support_radius_m`` (what changed). Every point is then projected on its
    voxel's plane: full resolution at the cost of a per-voxel choice.
    """
    other = b.planes
    planes = b.fitted_planes(min_points=4)
    usable = np.flatnonzero(planes.well_defined)
    if len(usable) == 0:
        return np.full(len(points), np.nan, np.float32)
    here = other.lookup_coords(voxel_coords(own.means, other.size_m))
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
    out = np.empty(len(points), dtype=np.float32)
    # In blocks of rows, so that the gathered planes stay in cache (the same arithmetic row by
    # row); np.take: the rows fancy indexing gives, gathered several times faster.
    for start in range(0, len(points), _BLOCK):
        block = slice(start, start + _BLOCK)
        voxel = own.point_voxel[block]
        per_point_plane = np.take(vox_plane, voxel)
        n = np.take(planes.normals, per_point_plane, axis=0)
        mu = np.take(planes.centres, per_point_plane, axis=0)
        d = np.einsum("ij,ij->i", n, points[block] - mu)
        out[block] = np.where(np.take(found, voxel), d, np.nan)
    return out


_BLOCK = 1 << 16
