"""Registration: align a comparison scan to its segment's reference.

The seed paper aligns with FPFH + RANSAC, then ICP (Sec. 3.3, Fig. 8). In a tube that aliases: the
geometry barely changes along the axis and fixtures repeat. So the wheel encoder's chainage is the
initial guess, and the refinement is ours, in two steps:

1. the cross-section: robust point-to-plane ICP (:mod:`.icp`), which holds x where the geometry
   cannot fix it;
2. the axis: offset, scale and the mount's shears from where the cross-section changes
   (:mod:`.along_track`), with the x uncertainty that detection needs.

FPFH + RANSAC (:mod:`.global_init`) remains the fallback when no prior exists.
"""

from __future__ import annotations

from concurrent.futures import Executor
from dataclasses import dataclass, field
from functools import cached_property
from typing import TypedDict

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict

from tubewatch.compare.register.along_track import (
    AlongTrackFit,
    AlongTrackParams,
    ReferenceFixtures,
    background_cells,
    comparison_rows,
    comparison_structure,
    fit_shifts,
    on_background,
    reference_fixtures,
    shifts_of_structure,
)
from tubewatch.compare.register.global_init import fpfh_ransac
from tubewatch.compare.register.icp import apply_transform, residual_rms, robust_icp
from tubewatch.compare.voxel import VoxelMap, build_voxel_map, fit_planes
from tubewatch.scan.lines import (
    LineStructure,
    estimate_line_spacing,
    line_spacing_sample,
    line_structure,
)
from tubewatch.scan.median import median
from tubewatch.scan.types import PointCloud, ProgressFn, no_progress, run_beside

__all__ = [
    "OUTDOOR_SCAN_PARAMS",
    "AlongTrackParams",
    "RegistrationParams",
    "RegistrationResult",
    "prior_from_origins",
    "register",
]


class RegistrationParams(BaseModel):
    """Registration settings; lengths in metres."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    voxel_size_m: float = 0.05
    """Voxels of the reference's plane map, the fit's targets (the paper's 5 cm)."""
    max_iterations: int = 30
    max_source_points: int = 100_000
    """Comparison points drawn for the fit."""
    max_correspondence_m: float = 0.30
    """Correspondence gate at the start; shrinks towards ``final_correspondence_m``."""
    final_correspondence_m: float = 0.08
    robust_scale_m: float = 0.05
    """Geman-McClure scale at the start; shrinks towards ``final_robust_scale_m``."""
    final_robust_scale_m: float = 0.015
    estimate_scale: bool = True
    """Estimate an along-track scale (encoder drift) in ICP where the geometry shows it."""
    degeneracy_threshold: float = 0.05
    """The tube axis (x, or the along-track scale) is degenerate when the normalised eigenvalue
    of its direction is below this: fewer than ~5 % of the correspondences constrain it."""
    degeneracy_threshold_other: float = 1e-3
    """Any other direction is degenerate below this."""
    along_track: AlongTrackParams | None = AlongTrackParams()
    """Fix x, scale and shears from fixtures (tube scans); None: keep ICP's x."""
    pooled_planes_above_spacing_m: float = 0.02
    """Where scan lines are farther apart than this, each target plane is fitted to its voxel's
    26 neighbours as well (a voxel then holds one line: no plane of its own); closer, to the
    voxel alone (pooled planes on a curved wall lean, and turn a round tube about its axis)."""
    translation_eps_m: float = 1e-4
    rotation_eps_rad: float = 1e-5
    global_fallback_voxel_m: float = 0.10


OUTDOOR_SCAN_PARAMS = RegistrationParams(
    voxel_size_m=0.25,
    estimate_scale=False,
    along_track=None,
    max_correspondence_m=1.0,
    final_correspondence_m=0.5,
    robust_scale_m=0.3,
    final_robust_scale_m=0.1,
    degeneracy_threshold=1e-4,
)
"""For scans that are not of a tube (e.g. ../shared/data/real-registration, outdoor scans tens of
metres across): a 25 cm voxel, wide gates, rigid (no along-track scale, no fixtures to fix x)."""


class AlongTrackJSON(TypedDict):
    """The along-track fit in :meth:`RegistrationResult.to_json_dict`: the coefficients of
    :class:`AlongTrackFit` (metres, metres per metre), ``fixtures`` measured, ``agreeing`` kept."""

    fixed: bool
    offset_m: float
    scale: float
    shear_y: float
    shear_z: float
    fixtures: int
    agreeing: int


class RegistrationJSON(TypedDict):
    """:meth:`RegistrationResult.to_json_dict` (metres; None for NaN)."""

    T_reference_comparison: list[list[float]]
    rmse_m: float
    converged: bool
    iterations: int
    degenerate_axes: list[str]
    scale_x: float
    n_inliers: int
    alignment_error_m: float
    along_track_sigma_m: float | None
    method: str
    along_track_windows: int
    along_track: AlongTrackJSON | None
    notes: list[str]


@dataclass(frozen=True, eq=False)
class RegistrationResult:
    """Outcome of :func:`register`.

    T_reference_comparison: (4, 4) float64, maps comparison-local points into the reference-local
        frame. It is affine: its first row carries the along-track scale and the mount's shears.
    rmse_m: RMS point-to-plane residual of the inliers (stable structure), metres.
    along_track: the fixtures' fit and its uncertainty (None: not attempted).
    """

    T_reference_comparison: NDArray[np.float64]
    rmse_m: float
    converged: bool
    iterations: int
    degenerate_axes: tuple[str, ...]
    scale_x: float = 0.0
    n_inliers: int = 0
    alignment_error_m: float = 0.0
    """The part of ``rmse_m`` that is misalignment, not sensor noise (enters the LoD)."""
    along_track_sigma_m: float = float("nan")
    """Median x uncertainty (1 sigma) over the comparison's points (NaN: no along-track step)."""
    eigenvalues: tuple[float, ...] = ()
    method: str = "prior+robust-icp"
    along_track_windows: int = 0
    """Fixture measurements that agreed with the along-track fit."""
    along_track: AlongTrackFit | None = None
    notes: tuple[str, ...] = field(default_factory=tuple)

    def apply(self, points: NDArray[np.floating]) -> NDArray[np.float64]:
        """Map comparison-local points (N, 3) into the reference-local frame."""
        return apply_transform(self.T_reference_comparison, points)

    def x_bound_at(self, points_in_reference: NDArray[np.floating]) -> NDArray[np.float64]:
        """(N,) how far x of the alignment may be off at points (N, 3) of the reference frame
        (metres; the fixtures' bound, or three sigma of the encoder where they could not fix
        x); NaN without an along-track step."""
        if self.along_track is None:
            return np.full(len(points_in_reference), np.nan)
        return self.along_track.x_bound_at(points_in_reference)

    def to_json_dict(self) -> RegistrationJSON:
        fit = self.along_track
        return {
            "T_reference_comparison": self.T_reference_comparison.tolist(),
            "rmse_m": self.rmse_m,
            "converged": self.converged,
            "iterations": self.iterations,
            "degenerate_axes": list(self.degenerate_axes),
            "scale_x": self.scale_x,
            "n_inliers": self.n_inliers,
            "alignment_error_m": self.alignment_error_m,
            "along_track_sigma_m": None
            if not np.isfinite(self.along_track_sigma_m)
            else self.along_track_sigma_m,
            "method": self.method,
            "along_track_windows": self.along_track_windows,
            "along_track": None
            if fit is None
            else {
                "fixed": fit.fixed,
                "offset_m": float(fit.coefficients[0]),
                "scale": float(fit.coefficients[1]),
                "shear_y": float(fit.coefficients[2]),
                "shear_z": float(fit.coefficients[3]),
                "fixtures": fit.n_measurements,
                "agreeing": fit.n_inliers,
            },
            "notes": list(self.notes),
        }


def prior_from_origins(reference: PointCloud, comparison: PointCloud) -> NDArray[np.float64]:
    """The encoder's guess: both clouds' origins are chainages, so the prior is a translation."""
    T = np.eye(4)
    T[:3, 3] = comparison.origin - reference.origin
    return T


def register(
    reference: PointCloud,
    comparison: PointCloud,
    params: RegistrationParams = RegistrationParams(),
    *,
    T_init: NDArray[np.float64] | None = None,
    global_init: bool = False,
    reference_map: VoxelMap | None = None,
    reference_lines: LineStructure | None = None,
    reference_points: NDArray[np.float64] | None = None,
    on_progress: ProgressFn = no_progress,
    side: Executor | None = None,
) -> RegistrationResult:
    """Align ``comparison`` to ``reference``.

    T_init: (4, 4) initial T_reference_comparison; None means the encoder's prior, read from the
        clouds' origins (both are chainages).
    global_init: no prior exists: the seed paper's FPFH + RANSAC gives the initial guess.
    reference_map: the reference's voxel map at ``voxel_size_m`` with covariances, when the
        caller has it already (the pipeline shares it with detection).
    reference_lines: the reference's line structure, when the caller has it already.
    reference_points: the reference's finite points as float64, when the caller has them
        already (the pipeline's scan model: a second copy of a 6 M-point scan is 144 MB).
    side: a second thread for what does not depend on the fit (the reference's fixtures, the
        comparison's patches), found there while ICP runs here: the same values either way.
    """
    ref = (
        reference.finite().points.astype(np.float64)
        if reference_points is None
        else reference_points
    )
    cmp = comparison.finite().points.astype(np.float64)
    if len(ref) < 100 or len(cmp) < 100:
        raise ValueError(f"too few finite points to register ({len(ref)} and {len(cmp)})")
    notes: list[str] = []
    method = "prior+robust-icp"
    if global_init:
        T_init = fpfh_ransac(ref, cmp, params)
        method = "fpfh-ransac+robust-icp"
        notes.append("no prior: FPFH + RANSAC used for the initial guess")
    elif T_init is None:
        T_init = prior_from_origins(reference, comparison)
    on_progress(0.05, "register: downsample")
    if reference_map is None:
        reference_map = build_voxel_map(ref, params.voxel_size_m, with_covariance=True)
    lines = line_structure(ref) if reference_lines is None else reference_lines
    spacing_ref = lines.spacing_m
    at = params.along_track
    # Beside the fit: the reference's fixtures, which the along-track steps read (from the
    # start), and the comparison's patches in its own frame, which the residual at the end
    # reads (beside the last ICP, whose sources are few: not beside an along-track step,
    # whose passes over the whole scan would add their temporaries to the patches').
    fixtures_later = (
        run_beside(side, reference_fixtures, ref, at, spacing_ref) if at is not None else None
    )
    pooled = spacing_ref > params.pooled_planes_above_spacing_m
    planes = fit_planes(reference_map, min_points=4, pooled=pooled, line_scan=lines.is_line_scan)
    if int(planes.well_defined.sum()) < 50:
        raise ValueError(
            f"the reference has only {int(planes.well_defined.sum())} planar patches: "
            "nothing to align to"
        )
    # Sources: raw points drawn uniformly. Voxel centroids, or one point per voxel, are biased
    # on a noisy surface that straddles a voxel boundary: a voxel holding only the noise's tail
    # weighs as much as a full one. A uniform draw keeps the noise zero-mean.
    cmp_ds = _subsample(cmp, params.max_source_points, 3)

    if at is None or fixtures_later is None:
        # 1. Robust ICP from the prior on everything (no tube: nothing to fix x with).
        on_progress(0.15, "register: icp")
        patches_later = run_beside(side, build_voxel_map, cmp, params.voxel_size_m)
        icp = robust_icp(reference_map, planes, cmp_ds, T_init, params, on_progress)
        T, degenerate, fit = icp.T, icp.degenerate, None
    else:
        # 1. The cross-section first, on what runs along the tube (walls, floor, trays): its
        # surfaces look the same at any x, so the encoder's x error cannot bias the fit the way
        # a bracket matched against the wall beside it would.
        background = background_cells(ref, at)
        src = cmp_ds[on_background(apply_transform(T_init, cmp_ds), background, at)]
        on_progress(0.15, "register: icp")
        # (ICP reports 0.15-0.85 of its own; here it is 0.15-0.5 of registration.)
        icp = robust_icp(
            reference_map,
            planes,
            src if len(src) >= 0.3 * len(cmp_ds) else cmp_ds,
            T_init,
            params,
            lambda f, stage: on_progress(0.15 + 0.5 * (f - 0.15), stage),
        )
        # 2. The axis from the fixtures; 3. the cross-section again with every surface, now
        # that fixtures meet their own counterparts; 4. the axis once more.
        ctx = _AlongTrackContext(ref, cmp, T_init, at, spacing_ref, fixtures_later.result())
        T, fit = ctx.step(icp.T)
        on_progress(0.6, "register: icp")
        again = params.model_copy(update={"max_iterations": 12})
        patches_later = run_beside(side, build_voxel_map, cmp, params.voxel_size_m)
        icp = robust_icp(reference_map, planes, cmp_ds, T, again, no_progress)
        on_progress(0.85, "register: along-track")
        T, fit = ctx.step(icp.T)
        notes.extend(fit.notes)
        degenerate = icp.degenerate
        if fit.fixed:
            degenerate = tuple(a for a in degenerate if a not in {"x", "scale_x"})
        else:
            degenerate = tuple(sorted({*degenerate, "x"}))

    # 3. How well stable structure agrees: RMS point-to-plane residual of 5 cm patch centroids
    # (sensor noise averaged down; changes trimmed as outliers).
    cmp_patches = patches_later.result()
    full = cmp_patches.counts >= 5
    rmse, n_in = residual_rms(
        planes.centres[planes.well_defined],
        planes.normals[planes.well_defined],
        apply_transform(T, cmp_patches.means[full]),
        params.final_correspondence_m,
        planes.well_defined_tree(),
    )
    # What of that RMS is misalignment: remove the noise a patch centroid keeps (sigma^2 / n).
    sigma = float(median(planes.sigma_m[planes.well_defined]))
    noise_var = float(np.mean(sigma**2 / cmp_patches.counts[full])) if full.any() else 0.0
    alignment_error = float(np.sqrt(max(rmse**2 - noise_var, 0.0))) if np.isfinite(rmse) else rmse
    along_sigma = float("nan")
    if fit is not None:
        sample = apply_transform(T, cmp_ds[:: max(1, len(cmp_ds) // 5000)])
        along_sigma = float(median(fit.sigma_x_at(sample)))
    on_progress(1.0, "register: done")
    return RegistrationResult(
        T_reference_comparison=T,
        rmse_m=rmse,
        converged=icp.converged,
        iterations=icp.iterations,
        degenerate_axes=tuple(degenerate),
        scale_x=float(T[0, 0] - 1.0),
        n_inliers=n_in,
        alignment_error_m=alignment_error,
        along_track_sigma_m=along_sigma,
        eigenvalues=tuple(float(v) for v in icp.eigenvalues),
        method=method,
        along_track_windows=fit.n_inliers if fit is not None else 0,
        along_track=fit,
        notes=tuple(notes),
    )


@dataclass(frozen=True)
class _AlongTrackContext:
    """What the along-track step needs beyond the current transform; ``fixtures``: the
    reference's (:func:`reference_fixtures` of ref, params and its line spacing), the same at
    every step."""

    ref: NDArray[np.float64]
    cmp: NDArray[np.float64]
    T_prior: NDArray[np.float64]
    params: AlongTrackParams
    reference_line_spacing_m: float
    fixtures: ReferenceFixtures

    @cached_property
    def structure_rows(self) -> NDArray[np.float64]:
        """The comparison's points :func:`comparison_structure` samples, gathered once."""
        return comparison_rows(self.cmp)

    @cached_property
    def line_spacing_points(self) -> NDArray[np.float64]:
        """The comparison's points :func:`estimate_line_spacing` looks at, gathered once."""
        sample = line_spacing_sample(len(self.cmp))
        return self.cmp if sample is None else np.take(self.cmp, sample, axis=0)

    def step(self, T: NDArray[np.float64]) -> tuple[NDArray[np.float64], AlongTrackFit]:
        """T with x, scale and shears fixed from the fixtures; where they cannot fix x, with
        the encoder's x (ICP's x is no evidence either)."""
        # fit_along_track(ref, apply_transform(T, cmp), ...) without moving every point: only
        # the samples it looks at (the same points, the same fit).
        for_spacing = self.line_spacing_points
        fit = fit_shifts(
            shifts_of_structure(
                self.fixtures,
                comparison_structure(self.structure_rows, self.fixtures, self.params, T),
                self.params,
                self.reference_line_spacing_m,
                estimate_line_spacing(apply_transform(T, for_spacing)),
            ),
            self.params,
        )
        if fit.fixed:
            return fit.matrix() @ T, fit
        return _keep_prior_along_x(T, self.T_prior, self.cmp), fit


def _subsample(points: NDArray[np.float64], n_max: int, seed: int = 0) -> NDArray[np.float64]:
    """At most n_max points drawn uniformly (with replacement: drawing without it costs a
    permutation of the whole cloud, and a repeat now and then changes nothing here)."""
    if len(points) <= n_max:
        return points
    return np.take(points, np.random.default_rng(seed).integers(0, len(points), n_max), axis=0)


def _keep_prior_along_x(
    T: NDArray[np.float64], T_prior: NDArray[np.float64], cmp: NDArray[np.float64]
) -> NDArray[np.float64]:
    """T with its along-track scale and x position (at the cloud's centre) taken from the
    prior: ICP's x is not evidence where the fixtures could not confirm it."""
    out = T.copy()
    centre = cmp.mean(axis=0)
    out[0, 0] = T_prior[0, 0]
    out[0, 3] += float(
        (T_prior[0, :3] @ centre + T_prior[0, 3]) - (out[0, :3] @ centre + out[0, 3])
    )
    return out
