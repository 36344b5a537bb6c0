"""Registration: align a comparison scan to its segment's reference.

The seed paper aligns with FPFH + RANSAC, then ICP (Sec. 3.3, Fig. 8). In a tube that aliases: the
geometry barely changes along the axis and fixtures repeat. So the wheel encoder's chainage is the
initial guess, and the refinement is ours:

1. robust point-to-plane ICP (Geman-McClure weights, so changed objects do not pull the fit) with
   an along-track scale term for the encoder's drift;
2. degeneracy from the eigenvalues of the normal equations (Zhang et al., ICRA 2016): directions
   the geometry cannot fix are not updated, so x stays at the encoder's value instead of drifting;
3. where x is degenerate for ICP, the along-track offset and scale come from matching where the
   cross-section changes (fixtures) window by window, fitted robustly as a line in x.

FPFH + RANSAC (Open3D) remains the fallback when no prior exists.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict
from scipy.ndimage import gaussian_filter1d
from scipy.spatial import cKDTree

from tubewatch.compare.voxel import (
    Planes,
    VoxelMap,
    build_voxel_map,
    fit_planes,
    pack_keys,
    voxel_coords,
)
from tubewatch.scan.lines import estimate_line_spacing
from tubewatch.scan.types import PointCloud, ProgressFn, no_progress

PARAM_NAMES = ("rx", "ry", "rz", "x", "y", "z", "scale_x")
_WORKERS = 2  # the KD-tree queries' threads: this machine class has two cores


class RegistrationParams(BaseModel):
    """Registration settings; lengths in metres."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    voxel_size_m: float = 0.05
    """Downsampling voxel for the fit (the paper's 5 cm)."""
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
    """Estimate an along-track scale (encoder drift)."""
    degeneracy_threshold: float = 0.05
    """The tube axis (x, or the along-track scale) is degenerate when the normalised eigenvalue
    of its direction is below this: fewer than ~5 % of the correspondences constrain it."""
    degeneracy_threshold_other: float = 1e-3
    """Any other direction is degenerate below this."""
    along_track: bool = True
    """Fix x (and scale) from fixtures when ICP finds x degenerate (tube scans only)."""
    estimate_shear: bool = True
    """Estimate an x-shift proportional to y (a slight mount yaw of the scanner)."""
    along_track_window_m: float = 2.0
    along_track_search_m: float = 0.20
    along_track_bin_m: float = 0.005
    along_track_smooth_m: float = 0.02
    """Gaussian smoothing of the fixture profile; at least 0.6 scan-line spacings."""
    along_track_min_windows: int = 3
    along_track_max_sigma_m: float = 0.006
    """The along-track fit is used only if its agreeing windows scatter less than this."""
    along_track_max_scale: float = 0.005
    """An along-track scale beyond 0.5 % is no encoder drift: the fit is not used."""
    along_track_inlier_m: float = 0.006
    """Windows whose shift lies within this of the fitted line agree with it."""
    translation_eps_m: float = 1e-4
    rotation_eps_rad: float = 1e-5
    global_fallback_voxel_m: float = 0.10


OUTDOOR_SCAN_PARAMS = RegistrationParams(
    voxel_size_m=0.25,
    estimate_scale=False,
    along_track=False,
    max_correspondence_m=1.0,
    final_correspondence_m=0.5,
    robust_scale_m=0.3,
    final_robust_scale_m=0.1,
    degeneracy_threshold=1e-4,
)
"""For scans that are not of a tube (e.g. ../shared/data/real-registration, outdoor scans tens of
metres across): a 25 cm voxel, wide gates, rigid (no along-track scale, no fixtures to fix x)."""


@dataclass(frozen=True)
class RegistrationResult:
    """Outcome of :func:`register`.

    T_reference_comparison: (4, 4) float64, maps comparison-local points into the reference-local
        frame. Its upper-left block is R @ diag(1 + scale_x, 1, 1): the along-track scale correction
        is part of the map (``scale_x`` is ~1e-3 for an encoder, 0 when not estimated).
    rmse_m: RMS point-to-plane residual of the inliers (stable structure), metres.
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
    """Uncertainty (1 sigma) of x as fixed by the fixtures' windows (NaN: not fixed)."""
    eigenvalues: tuple[float, ...] = ()
    method: str = "prior+robust-icp"
    along_track_windows: int = 0
    notes: tuple[str, ...] = field(default_factory=tuple)

    def apply(self, points: NDArray[np.floating]) -> NDArray[np.float64]:
        """Map comparison-local points (N, 3) into the reference-local frame."""
        return _apply(self.T_reference_comparison, points)

    def to_json_dict(self) -> dict:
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
    on_progress: ProgressFn = no_progress,
) -> RegistrationResult:
    """Align ``comparison`` to ``reference``.

    T_init: (4, 4) initial T_reference_comparison; None means the encoder's prior, read from the
        clouds' origins (both are chainages).
    global_init: no prior exists: the seed paper's FPFH + RANSAC gives the initial guess.
    reference_map: the reference's voxel map at ``voxel_size_m`` with covariances, when the
        caller has it already (the pipeline shares it with detection).
    """
    ref = reference.finite().points.astype(np.float64)
    cmp = comparison.finite().points.astype(np.float64)
    if len(ref) < 100 or len(cmp) < 100:
        raise ValueError(f"too few finite points to register ({len(ref)} and {len(cmp)})")
    notes: list[str] = []
    method = "prior+robust-icp"
    if global_init:
        T_init = _global_fpfh_ransac(ref, cmp, params)
        method = "fpfh-ransac+robust-icp"
        notes.append("no prior: FPFH + RANSAC used for the initial guess")
    elif T_init is None:
        T_init = prior_from_origins(reference, comparison)
    on_progress(0.05, "register: downsample")
    if reference_map is None:
        reference_map = build_voxel_map(ref, params.voxel_size_m, with_covariance=True)
    # Targets: centroids of voxels that hold a plane; normals from the voxel's own covariance.
    planes = fit_planes(reference_map, min_points=4)
    ref_ds = planes.centres[planes.well_defined]
    normals = planes.normals[planes.well_defined]
    if len(ref_ds) < 50:
        raise ValueError(
            f"the reference has only {len(ref_ds)} planar patches: nothing to align to"
        )
    # Sources: raw points drawn uniformly. Voxel centroids, or one point per voxel, are biased
    # on a noisy surface that straddles a voxel boundary: a voxel holding only the noise's tail
    # weighs as much as a full one. A uniform draw keeps the noise zero-mean.
    cmp_ds = _subsample(cmp, params.max_source_points, 3)
    on_progress(0.15, "register: icp")
    icp = _robust_icp(reference_map, planes, cmp_ds, T_init, params, on_progress)
    T = icp.T
    degenerate = icp.degenerate
    windows = 0
    along_sigma = float("nan")
    # Along-track always: even where ICP claims to see x (sparse lines give planes tilted by
    # chance), the fixtures' ends are the honest witnesses of x.
    if params.along_track:
        on_progress(0.85, "register: along-track")
        shift = _along_track(ref, _apply(T, cmp), params)
        windows = shift.windows
        trusted = (
            shift.windows >= params.along_track_min_windows
            and shift.sigma_m <= params.along_track_max_sigma_m
            and abs(shift.scale) <= params.along_track_max_scale
        )
        if trusted:
            notes.append(
                f"along-track: {shift.windows} windows with fixtures agree within "
                f"{shift.sigma_m * 1000:.1f} mm; offset {shift.offset_m * 1000:.1f} mm, "
                f"scale {shift.scale * 1e3:.3f} per mille"
            )
            T = _compose_along_track(T, shift.offset_m, shift.scale, shift.centre_x)
            # The fit's uncertainty: the windows' scatter over the root of their number.
            along_sigma = shift.sigma_m / np.sqrt(shift.windows)
            degenerate = tuple(a for a in degenerate if a not in {"x", "scale_x"})
            if params.estimate_shear:
                T, shear_note = _along_track_shear(ref, cmp, T, params)
                notes.append(shear_note)
        else:
            # Sparse lines or few fixtures: the windows disagree. An estimate that cannot be
            # trusted is worse than the encoder's, which stays (detection widens its x
            # tolerance accordingly).
            notes.append(
                f"along-track: {shift.windows} agreeing windows, scatter "
                f"{shift.sigma_m * 1000:.1f} mm: not trusted; x stays as before"
            )
            T = _keep_prior_along_x(T, T_init, cmp)
            degenerate = tuple(sorted({*degenerate, "x"}))
    # RMS of point-to-plane residuals of 5 cm patch centroids: sensor noise averaged down, so
    # it measures the alignment of stable structure (changes are trimmed as outliers).
    cmp_patches = build_voxel_map(cmp, params.voxel_size_m)
    full = cmp_patches.counts >= 5
    rmse, n_in = _residual_rms(
        ref_ds, normals, _apply(T, cmp_patches.means[full]), params.final_correspondence_m
    )
    # What of that RMS is misalignment: remove the noise a patch centroid keeps (sigma^2 / n).
    sigma = float(np.median(planes.sigma_m[planes.well_defined]))
    noise_var = float(np.mean(sigma**2 / cmp_patches.counts[full])) if full.any() else 0.0
    alignment_error = float(np.sqrt(max(rmse**2 - noise_var, 0.0))) if np.isfinite(rmse) else rmse
    on_progress(1.0, "register: done")
    A = T[:3, :3]
    scale = float(np.linalg.norm(A[:, 0]) - 1.0)
    return RegistrationResult(
        T_reference_comparison=T,
        rmse_m=rmse,
        converged=icp.converged,
        iterations=icp.iterations,
        degenerate_axes=tuple(degenerate),
        scale_x=scale,
        n_inliers=n_in,
        alignment_error_m=alignment_error,
        along_track_sigma_m=along_sigma,
        eigenvalues=tuple(float(v) for v in icp.eigenvalues),
        method=method,
        along_track_windows=windows,
        notes=tuple(notes),
    )


# --- robust point-to-plane ICP with a scale term ----------------------------------------------


@dataclass(frozen=True)
class _IcpOutcome:
    T: NDArray[np.float64]
    converged: bool
    iterations: int
    degenerate: tuple[str, ...]
    eigenvalues: NDArray[np.float64]


def _apply(T: NDArray[np.float64], points: NDArray[np.floating]) -> NDArray[np.float64]:
    """T (4, 4) applied to points (N, 3). Written out per column: numpy's matmul of an
    (N, 3) array with a strided 3x3 was ten times slower here."""
    out = np.empty((len(points), 3), dtype=np.float64)
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    for i in range(3):
        out[:, i] = T[i, 0] * x + T[i, 1] * y + T[i, 2] * z + T[i, 3]
    return out


def _rotation(omega: NDArray[np.float64]) -> NDArray[np.float64]:
    """Rodrigues' formula for a rotation vector (3,)."""
    theta = float(np.linalg.norm(omega))
    if theta < 1e-12:
        return np.eye(3)
    k = omega / theta
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * K + (1 - np.cos(theta)) * K @ K


def _robust_icp(
    vmap: VoxelMap,
    planes: Planes,
    source: NDArray[np.float64],
    T_init: NDArray[np.float64],
    params: RegistrationParams,
    on_progress: ProgressFn,
) -> _IcpOutcome:
    """Gauss-Newton on n . (A p + b - q) with Geman-McClure weights and remapped degeneracy.

    Parameters are a rotation vector, a translation and (optionally) an along-track scale about
    the target's centroid. The normal equations are scaled so rotations are in metres at the
    cloud's radius; eigenvalues divided by the summed weight say what fraction of the
    correspondences constrain each direction.

    Correspondences: first the nearest plane centroid (reaches across the prior's error), then,
    once the gate has shrunk, the plane of the voxel a point falls in. The latter is unbiased: a
    voxel's least-squares plane leaves its own points zero mean residual, where a nearest
    centroid near an edge belongs to the other face and pulls the fit.
    """
    well = planes.well_defined
    target = planes.centres[well]
    normals = planes.normals[well]
    tree = cKDTree(target)
    coarse = source[::5]
    centre = target.mean(axis=0)
    # Lever arms: a rotation about x moves points by its angle times their distance from x.
    d2 = (target - centre) ** 2
    arms = np.sqrt(
        np.array([d2[:, 1] + d2[:, 2], d2[:, 0] + d2[:, 2], d2[:, 0] + d2[:, 1]]).mean(1)
    )
    length_x = float(np.sqrt(d2[:, 0].mean())) or 1.0
    n_params = 7 if params.estimate_scale else 6
    D = np.concatenate([1 / np.maximum(arms, 1e-3), [1.0] * 3, [1 / length_x]])[:n_params]
    T = T_init.copy()
    converged = False
    degenerate: tuple[str, ...] = ()
    evals = np.zeros(n_params)
    it = 0
    for it in range(1, params.max_iterations + 1):
        frac = min(1.0, (it - 1) / max(1, params.max_iterations // 2))
        gate = params.max_correspondence_m + frac * (
            params.final_correspondence_m - params.max_correspondence_m
        )
        scale_k = params.robust_scale_m + frac * (
            params.final_robust_scale_m - params.robust_scale_m
        )
        if frac < 1.0:
            # Coarse iterations: a fifth of the sources is plenty to pull in from the prior.
            moved = _apply(T, coarse)
            dist, idx = tree.query(moved, k=1, distance_upper_bound=gate, workers=_WORKERS)
            ok = np.isfinite(dist)
            q_all, n_all = target, normals
        else:
            moved = _apply(T, source)
            vox = vmap.lookup(pack_keys(voxel_coords(moved, vmap.size_m)))
            ok = vox >= 0
            ok[ok] = well[vox[ok]]
            idx = np.where(ok, vox, 0)
            q_all, n_all = planes.centres, planes.normals
        if ok.sum() < 50:
            break
        p = moved[ok] - centre
        q = q_all[idx[ok]] - centre
        n = n_all[idx[ok]]
        r = np.einsum("ij,ij->i", n, p - q)
        w = 1.0 / (1.0 + (r / scale_k) ** 2) ** 2
        cols = [np.cross(p, n), n]
        if n_params == 7:
            cols.append((n[:, 0] * p[:, 0])[:, None])
        J = np.hstack(cols) * D
        H = (J * w[:, None]).T @ J
        g = (J * w[:, None]).T @ r
        delta, evals, degenerate = _solve_with_degeneracy(H, g, float(w.sum()), params)
        delta = delta * D
        dR = _rotation(delta[:3])
        step = np.eye(4)
        A_scale = np.eye(3)
        if n_params == 7:
            A_scale[0, 0] = 1.0 + delta[6]
        step[:3, :3] = dR @ A_scale
        # The update acts about the centre: p' = dR S (p - c) + c + t.
        step[:3, 3] = centre - step[:3, :3] @ centre + delta[3:6]
        T = step @ T
        on_progress(0.15 + 0.7 * it / params.max_iterations, "register: icp")
        if (
            np.linalg.norm(delta[3:6]) < params.translation_eps_m
            and np.linalg.norm(delta[:3]) < params.rotation_eps_rad
            and frac >= 1.0
        ):
            converged = True
            break
    return _IcpOutcome(T, converged, it, degenerate, evals)


def _axis_information(H: NDArray[np.float64], i: int, wsum: float) -> float:
    """What the data says about parameter i once all others are free (its Schur complement),
    per unit of correspondence weight: ~mean(n_x^2) for x, ~0 in a featureless tube."""
    rest = [j for j in range(len(H)) if j != i]
    Hrr = H[np.ix_(rest, rest)]
    h = H[rest, i]
    try:
        info = H[i, i] - h @ np.linalg.solve(Hrr, h)
    except np.linalg.LinAlgError:
        info = 0.0
    return float(info) / max(wsum, 1e-12)


def _solve_with_degeneracy(
    H: NDArray[np.float64], g: NDArray[np.float64], wsum: float, params: RegistrationParams
) -> tuple[NDArray[np.float64], NDArray[np.float64], tuple[str, ...]]:
    """Gauss-Newton step -H^-1 g that leaves unconstrained directions where they are.

    The tube axis is tested first and on its own: x (and the along-track scale) is degenerate
    when its Schur-complement information is below ``degeneracy_threshold``; then it is held at
    its current value (the encoder's) and the rest is solved exactly. Remaining directions are
    degenerate when their normalised eigenvalue is below ``degeneracy_threshold_other``
    (solution remapping, Zhang et al. 2016).
    """
    n = len(H)
    axis_params = [i for i in (3, 6) if i < n]
    held = [i for i in axis_params if _axis_information(H, i, wsum) < params.degeneracy_threshold]
    free = [i for i in range(n) if i not in held]
    Hf = H[np.ix_(free, free)]
    lam, V = np.linalg.eigh(Hf)
    norm_lam = lam / max(wsum, 1e-12)
    good = norm_lam > params.degeneracy_threshold_other
    inv = np.where(good, 1.0 / np.where(good, lam, 1.0), 0.0)
    delta = np.zeros(n)
    delta[free] = -(V * inv) @ (V.T @ g[free])
    names = {PARAM_NAMES[i] for i in held}
    for j in np.flatnonzero(~good):
        names.add(PARAM_NAMES[free[int(np.argmax(np.abs(V[:, j])))]])
    evals = np.array([_axis_information(H, i, wsum) for i in range(n)])
    return delta, evals, tuple(sorted(names))


def _residual_rms(
    target: NDArray[np.float64],
    normals: NDArray[np.float64],
    moved: NDArray[np.float64],
    gate_m: float,
) -> tuple[float, int]:
    dist, idx = cKDTree(target).query(moved, k=1, distance_upper_bound=gate_m, workers=-1)
    ok = np.isfinite(dist)
    if not ok.any():
        return float("nan"), 0
    r = np.einsum("ij,ij->i", normals[idx[ok]], moved[ok] - target[idx[ok]])
    # Inliers: stable structure, not the changes (3 robust sigmas).
    mad = 1.4826 * np.median(np.abs(r - np.median(r)))
    inl = np.abs(r) <= max(3 * mad, 1e-4)
    return float(np.sqrt(np.mean(r[inl] ** 2))), int(inl.sum())


# --- along-track alignment from fixtures -------------------------------------------------------


@dataclass(frozen=True)
class _AlongTrack:
    offset_m: float
    scale: float
    centre_x: float
    windows: int
    structure_y_m: float = 0.0
    window_shifts_m: tuple[float, ...] = ()
    sigma_m: float = float("nan")
    """Scatter of the agreeing windows about the fit (robust standard deviation)."""


def _cell_keys(points: NDArray[np.float64], cell_m: float) -> NDArray[np.int64]:
    yz = np.floor(points[:, 1:] / cell_m).astype(np.int64) + (1 << 20)
    return (yz[:, 0] << 21) | yz[:, 1]


def _structure_profile(
    points: NDArray[np.float64],
    background: NDArray[np.int64],
    x0: float,
    n_bins: int,
    bin_m: float,
    cell_m: float,
    smooth_bins: float,
) -> NDArray[np.float64]:
    """Per x-bin fraction of points off the tube's constant cross-section (NaN where empty)."""
    is_structure = ~np.isin(_cell_keys(points, cell_m), background)
    b = np.floor((points[:, 0] - x0) / bin_m).astype(np.int64)
    ok = (b >= 0) & (b < n_bins)
    total = np.bincount(b[ok], minlength=n_bins).astype(np.float64)
    struct = np.bincount(b[ok], weights=is_structure[ok].astype(np.float64), minlength=n_bins)
    # Scan lines sample x discretely (15-85 mm apart): smooth over about a line spacing so the
    # profile is a continuous function whose correlation peak can be interpolated.
    total = gaussian_filter1d(total, smooth_bins, mode="constant")
    struct = gaussian_filter1d(struct, smooth_bins, mode="constant")
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(total > 1e-3 * total.max(), struct / np.maximum(total, 1e-12), np.nan)


def _subsample(points: NDArray[np.float64], n_max: int, seed: int = 0) -> NDArray[np.float64]:
    """At most n_max points drawn uniformly (with replacement: drawing without it costs a
    permutation of the whole cloud, and a repeat now and then changes nothing here)."""
    if len(points) <= n_max:
        return points
    return points[np.random.default_rng(seed).integers(0, len(points), n_max)]


def _along_track(
    ref: NDArray[np.float64], cmp_in_ref: NDArray[np.float64], params: RegistrationParams
) -> _AlongTrack:
    """Offset and scale along x from where the cross-section changes (fixtures).

    Cross-section cells that the reference occupies along most of its length are the tube
    itself; points elsewhere are fixtures. In windows of ``along_track_window_m`` the fixture
    fraction per x-bin of both scans is cross-correlated over +-``along_track_search_m``; the
    shifts of windows with a clear peak are fitted as offset + scale * (x - centre) by
    iteratively reweighted least squares, so a moved object in one window does not bend the fit.
    """
    cell = 0.04
    slab = 0.25
    ref = _subsample(ref, 600_000, 1)
    cmp_in_ref = _subsample(cmp_in_ref, 600_000, 2)
    cells = _cell_keys(ref, cell)
    xs = np.floor((ref[:, 0] - ref[:, 0].min()) / slab).astype(np.int64)
    pairs = np.unique(cells * 100_000 + xs)
    ucells, per_cell = np.unique(pairs // 100_000, return_counts=True)
    n_slabs = len(np.unique(xs))
    background = ucells[per_cell >= 0.5 * n_slabs]
    bin_m = params.along_track_bin_m
    x_min, x_max = float(ref[:, 0].min()), float(ref[:, 0].max())
    n_bins = int(np.ceil((x_max - x_min) / bin_m)) + 1
    # Smooth over at least a scan-line spacing, or the profiles' sampling pattern (where the
    # lines happen to fall) dominates the correlation instead of the fixtures.
    spacing = estimate_line_spacing(ref)
    smooth = max(params.along_track_smooth_m, 0.6 * spacing) / bin_m
    structure_y = float(np.mean(ref[~np.isin(cells, background), 1])) if len(ref) else 0.0
    prof_ref = _structure_profile(ref, background, x_min, n_bins, bin_m, cell, smooth)
    prof_cmp = _structure_profile(cmp_in_ref, background, x_min, n_bins, bin_m, cell, smooth)
    max_lag = int(round(params.along_track_search_m / bin_m))
    win = int(round(params.along_track_window_m / bin_m))
    centres, shifts, weights = [], [], []
    for start in range(0, max(1, n_bins - win // 2), win // 2):
        sl = slice(start, min(start + win, n_bins))
        a = prof_ref[sl]
        ok = np.isfinite(a)
        # A window needs fixtures: a fraction that rises well above its floor somewhere.
        if ok.sum() < 20 or np.nanmax(a) - np.nanmedian(a) < 0.005:
            continue
        lag, quality = _best_lag(a, prof_cmp, sl, max_lag)
        if lag is None:
            continue
        centres.append(x_min + (sl.start + (sl.stop - sl.start) / 2) * bin_m)
        # cmp feature at x + s matches ref feature at x: the cmp cloud must move by -s.
        shifts.append(-lag * bin_m)
        weights.append(quality)
    centre_x = float(np.mean(cmp_in_ref[:, 0]))
    if not centres:
        return _AlongTrack(0.0, 0.0, centre_x, 0, structure_y)
    c = np.asarray(centres)
    s = np.asarray(shifts)
    w0 = np.asarray(weights)
    if len(c) < 3 or np.ptp(c) < params.along_track_window_m:
        # Too few windows for a slope: an offset only (robust: the weighted median).
        return _AlongTrack(
            float(np.median(s)),
            0.0,
            centre_x,
            len(c),
            structure_y,
            tuple(s),
            params.along_track_inlier_m,
        )
    beta, inliers = _robust_line(c - centre_x, s, w0, params.along_track_inlier_m)
    res = s[inliers] - (beta[0] + beta[1] * (c[inliers] - centre_x))
    # Residuals of a line fitted through its own points understate the scatter: scale up by
    # the degrees of freedom used (two for a line, one for an offset).
    used = 2 if beta[1] != 0.0 else 1
    dof = max(len(res) - used, 1)
    sigma = float(1.4826 * np.median(np.abs(res)) * np.sqrt(len(res) / dof))
    if len(res) < 3:
        sigma = params.along_track_inlier_m
    return _AlongTrack(
        float(beta[0]),
        float(beta[1]),
        centre_x,
        int(inliers.sum()),
        structure_y,
        tuple(s[inliers]),
        sigma,
    )


def _robust_line(
    x: NDArray[np.float64], s: NDArray[np.float64], w: NDArray[np.float64], tol_m: float
) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """s ~ b0 + b1 x from window shifts with outliers (a moved object, a wrong peak).

    Every pair of windows proposes a line; the one most windows agree with (within tol_m)
    wins, then a weighted least-squares fit on its inliers. With a dozen windows that is a few
    dozen candidates: exhaustive, no randomness.
    """
    n = len(x)
    best = np.zeros(n, dtype=bool)
    for i in range(n):
        for j in range(i + 1, n):
            if abs(x[j] - x[i]) < 1e-6:
                continue
            b1 = (s[j] - s[i]) / (x[j] - x[i])
            b0 = s[i] - b1 * x[i]
            inl = np.abs(s - (b0 + b1 * x)) <= tol_m
            if inl.sum() > best.sum():
                best = inl
    if best.sum() < 4:
        # Fewer than four windows on one line: two of them define any line, so a slope would
        # be chance. The most agreed offset, no slope.
        votes = [(np.abs(s - v) <= tol_m).sum() for v in s]
        best = np.abs(s - s[int(np.argmax(votes))]) <= tol_m
        return np.array([float(np.median(s[best])), 0.0]), best
    X = np.stack([np.ones(best.sum()), x[best]], axis=1)
    sw = np.sqrt(w[best])
    beta = np.linalg.lstsq(X * sw[:, None], s[best] * sw, rcond=None)[0]
    return beta, best


def _best_lag(
    a: NDArray[np.float64], prof_cmp: NDArray[np.float64], sl: slice, max_lag: int
) -> tuple[float | None, float]:
    """Sub-bin lag maximising the normalised correlation of ``a`` with the shifted profile."""
    scores = np.full(2 * max_lag + 1, -np.inf)
    for j, lag in enumerate(range(-max_lag, max_lag + 1)):
        lo, hi = sl.start + lag, sl.stop + lag
        if lo < 0 or hi > len(prof_cmp):
            continue
        b = prof_cmp[lo:hi]
        ok = np.isfinite(a) & np.isfinite(b)
        if ok.sum() < 20:
            continue
        aa = a[ok] - a[ok].mean()
        bb = b[ok] - b[ok].mean()
        den = float(np.sqrt((aa**2).sum() * (bb**2).sum()))
        if den > 0:
            scores[j] = float((aa * bb).sum() / den)
    j = int(np.argmax(scores))
    if not np.isfinite(scores[j]) or scores[j] < 0.7 or j in (0, len(scores) - 1):
        return None, 0.0
    y0, y1, y2 = scores[j - 1], scores[j], scores[j + 1]
    den = y0 - 2 * y1 + y2
    frac = 0.5 * (y0 - y2) / den if np.isfinite(den) and den < 0 else 0.0
    return (j - max_lag) + float(np.clip(frac, -0.5, 0.5)), float(scores[j])


def _along_track_shear(
    ref: NDArray[np.float64],
    cmp: NDArray[np.float64],
    T: NDArray[np.float64],
    params: RegistrationParams,
) -> tuple[NDArray[np.float64], str]:
    """x-shift proportional to y: a scan plane turned about z (mount yaw) shifts the fixtures
    of one wall forwards and of the other backwards. Offsets of the two sides' fixtures give it."""
    moved = _apply(T, cmp)
    y_mid = float(np.median(ref[:, 1]))
    sides = []
    for sign in (1.0, -1.0):
        r = ref[sign * (ref[:, 1] - y_mid) > 0.1]
        c = moved[sign * (moved[:, 1] - y_mid) > 0.1]
        if len(r) < 1000 or len(c) < 1000:
            return T, "along-track shear: one side has no points"
        side = _along_track(r, c, params)
        if side.windows < 2:
            return T, "along-track shear: too few fixtures on one side; not estimated"
        sides.append(side)
    left, right = sides
    dy = left.structure_y_m - right.structure_y_m
    if abs(dy) < 0.3:
        return T, "along-track shear: fixtures not spread across the tube; not estimated"
    # After the global fit each side's residual shift is a constant: its median over windows
    # ignores a window whose fixture moved.
    off_l = float(np.median(left.window_shifts_m))
    off_r = float(np.median(right.window_shifts_m))
    spread = max(
        float(np.median(np.abs(np.asarray(side.window_shifts_m) - off)))
        for side, off in ((left, off_l), (right, off_r))
    )
    if spread > params.along_track_inlier_m:
        return (
            T,
            f"along-track shear: the sides' windows disagree ({spread * 1e3:.1f} mm); "
            "not estimated",
        )
    k = (off_l - off_r) / dy
    if abs(k) > 0.03:  # beyond 1.7 degrees of yaw: a mismatch, not a mount error
        return T, f"along-track shear {k * 1e3:.2f} per mille rejected as implausible"
    S = np.eye(4)
    S[0, 1] = k
    S[0, 3] = 0.5 * (off_l + off_r) - k * 0.5 * (left.structure_y_m + right.structure_y_m)
    return S @ T, f"along-track shear {k * 1e3:.2f} mm per m of y (mount yaw)"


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


def _compose_along_track(
    T: NDArray[np.float64], offset_m: float, scale: float, centre_x: float
) -> NDArray[np.float64]:
    """Prepend x' = x + offset + scale * (x - centre_x) to T (acting in the reference frame)."""
    S = np.eye(4)
    S[0, 0] = 1.0 + scale
    S[0, 3] = offset_m - scale * centre_x
    return S @ T


# --- global fallback: the paper's FPFH + RANSAC ------------------------------------------------


def _global_fpfh_ransac(
    ref: NDArray[np.float64], cmp: NDArray[np.float64], params: RegistrationParams
) -> NDArray[np.float64]:
    """The seed paper's coarse step (Sec. 3.3): FPFH features matched with RANSAC (Open3D)."""
    import open3d as o3d

    v = params.global_fallback_voxel_m
    reg = o3d.pipelines.registration

    def prep(points: NDArray[np.float64]) -> tuple:
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points)).voxel_down_sample(v)
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * v, max_nn=30))
        feat = reg.compute_fpfh_feature(  # type: ignore[call-arg]
            pc, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * v, max_nn=100)
        )
        return pc, feat

    src, fs = prep(cmp)
    tgt, ft = prep(ref)
    result = reg.registration_ransac_based_on_feature_matching(
        src,
        tgt,
        fs,
        ft,
        True,
        1.5 * v,
        reg.TransformationEstimationPointToPoint(False),
        3,
        [
            reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
            reg.CorrespondenceCheckerBasedOnDistance(1.5 * v),
        ],
        reg.RANSACConvergenceCriteria(100000, 0.999),
    )
    return np.asarray(result.transformation, dtype=np.float64)
