"""Robust point-to-plane ICP with an along-track scale term and remapped degeneracy.

The comparison's points are pulled onto the reference's local planes (Geman-McClure weights, so
changed objects do not pull the fit). The normal equations say which directions the geometry
fixes (Zhang et al., ICRA 2016): in a tube, x (and the along-track scale) usually not; those are
held at their current value instead of drifting, and fixed later from the fixtures.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from tubewatch.compare.voxel import Planes, VoxelMap, voxel_coords
from tubewatch.scan.median import median
from tubewatch.scan.types import ProgressFn

if TYPE_CHECKING:
    from tubewatch.compare.register import RegistrationParams

PARAM_NAMES = ("rx", "ry", "rz", "x", "y", "z", "scale_x")
_WORKERS = 2  # the KD-tree queries' threads: this machine class has two cores


@dataclass(frozen=True)
class _IcpOutcome:
    T: NDArray[np.float64]
    converged: bool
    iterations: int
    degenerate: tuple[str, ...]
    eigenvalues: NDArray[np.float64]


_CHUNK = 1 << 16


def apply_transform(T: NDArray[np.float64], points: NDArray[np.floating]) -> NDArray[np.float64]:
    """T (4, 4) applied to points (N, 3). Written out per column: numpy's matmul of an
    (N, 3) array with a strided 3x3 was ten times slower here; in blocks of rows, so the
    temporaries stay in cache (twice as fast on a full scan, the same arithmetic)."""
    out = np.empty((len(points), 3), dtype=np.float64)
    for start in range(0, len(points), _CHUNK):
        block = points[start : start + _CHUNK]
        o = out[start : start + _CHUNK]
        x, y, z = block[:, 0], block[:, 1], block[:, 2]
        for i in range(3):
            o[:, i] = T[i, 0] * x + T[i, 1] * y + T[i, 2] * z + T[i, 3]
    return out


def _rotation(omega: NDArray[np.float64]) -> NDArray[np.float64]:
    """Rodrigues' formula for a rotation vector (3,)."""
    theta = float(np.linalg.norm(omega))
    if theta < 1e-12:
        return np.eye(3)
    k = omega / theta
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    R: NDArray[np.float64] = np.eye(3) + np.sin(theta) * K + (1 - np.cos(theta)) * K @ K
    return R


def robust_icp(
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
    tree = planes.well_defined_tree()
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
    last: tuple[NDArray[np.float64], float] | None = None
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
            moved = apply_transform(T, coarse)
            dist, idx = tree.query(moved, k=1, distance_upper_bound=gate, workers=_WORKERS)
            ok = np.isfinite(dist)
            q_all, n_all = target, normals
        else:
            moved = apply_transform(T, source)
            vox = vmap.lookup_coords(voxel_coords(moved, vmap.size_m))
            ok = vox >= 0
            ok[ok] = well[vox[ok]]
            idx = np.where(ok, vox, 0)
            q_all, n_all = planes.centres, planes.normals
        if ok.sum() < 50:
            break
        p = moved[ok] - centre
        pick = idx[ok]
        q = np.take(q_all, pick, axis=0) - centre
        n = np.take(n_all, pick, axis=0)
        r = np.einsum("ij,ij->i", n, p - q)
        w = 1.0 / (1.0 + (r / scale_k) ** 2) ** 2
        J = _jacobian(p, n, D)
        Jw = J * w[:, None]
        H = Jw.T @ J
        g = Jw.T @ r
        wsum = float(w.sum())
        delta, degenerate = _solve_with_degeneracy(H, g, wsum, params)
        last = (H, wsum)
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
    if last is not None:
        # What the data says about each parameter, at the last step taken.
        evals = np.array([_axis_information(last[0], i, last[1]) for i in range(n_params)])
    return _IcpOutcome(T, converged, it, degenerate, evals)


def _jacobian(
    p: NDArray[np.float64], n: NDArray[np.float64], D: NDArray[np.float64]
) -> NDArray[np.float64]:
    """(K, 6 or 7) rows [p x n, n, (n_x p_x)] scaled by D (6 or 7,), written column by column
    into one array: the products np.cross and np.hstack form, without their temporaries."""
    J = np.empty((len(p), len(D)))
    p0, p1, p2 = p[:, 0], p[:, 1], p[:, 2]
    n0, n1, n2 = n[:, 0], n[:, 1], n[:, 2]
    J[:, 0] = (p1 * n2 - p2 * n1) * D[0]
    J[:, 1] = (p2 * n0 - p0 * n2) * D[1]
    J[:, 2] = (p0 * n1 - p1 * n0) * D[2]
    for k, nk in enumerate((n0, n1, n2)):
        J[:, 3 + k] = nk * D[3 + k]
    if len(D) == 7:
        J[:, 6] = (n0 * p0) * D[6]
    return J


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
) -> tuple[NDArray[np.float64], tuple[str, ...]]:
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
    return delta, tuple(sorted(names))


def residual_rms(
    target: NDArray[np.float64],
    normals: NDArray[np.float64],
    moved: NDArray[np.float64],
    gate_m: float,
    tree: cKDTree | None = None,
) -> tuple[float, int]:
    """RMS point-to-plane residual (and inlier count) of ``moved`` (M, 3) against the nearest
    of the planes ``target``, ``normals`` (K, 3) within ``gate_m``; ``tree``: a KD-tree of
    ``target`` when the caller has one."""
    tree = cKDTree(target) if tree is None else tree
    dist, idx = tree.query(moved, k=1, distance_upper_bound=gate_m, workers=-1)
    ok = np.isfinite(dist)
    if not ok.any():
        return float("nan"), 0
    r = np.einsum("ij,ij->i", normals[idx[ok]], moved[ok] - target[idx[ok]])
    # Inliers: stable structure, not the changes (3 robust sigmas).
    mad = 1.4826 * median(np.abs(r - median(r)))
    inl = np.abs(r) <= max(3 * mad, 1e-4)
    return float(np.sqrt(np.mean(r[inl] ** 2))), int(inl.sum())
