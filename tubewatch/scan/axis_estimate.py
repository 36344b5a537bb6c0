"""The scanner's axis, estimated from the points of one scan when nobody stated it.

A 2D LiDAR fires its beams at a constant angular increment about its rotation axis. Seen from
the true axis, consecutive beams of a line are exactly one increment apart *whatever the range
noise*, because range noise moves a point along its own ray. Seen from anywhere else, the
increments vary with the range and the incidence of each surface, in proportion to the offset.
So the axis is where the angular steps between consecutive beams are most uniform:

    axis = argmin_c  MAD(step_i(c)) / |median(step_i(c))|

Consecutive beams are taken in the file's order when it is the firing order (as a scanner
writes it), else by sorting, about the candidate axis, the points of thin slices across the
tube (one scan line each; the slice width follows the line spacing). Dropped beams make steps
of several increments and line ends make large ones; the median and MAD ignore both. A coarse
grid over the cross-section, refined to a tenth of a millimetre, finds the minimum; windows
along the tube give the uncertainty (their scatter, which also shows a mover that rolls).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from tubewatch.scan.geometry import ScannerGeometry
from tubewatch.scan.lines import estimate_line_spacing
from tubewatch.scan.median import median
from tubewatch.scan.types import PointCloud, finite_rows

MAX_UNIFORMITY = 0.05
"""Above this relative spread of the steps at the best axis the estimate is not trusted: the
cloud is not a 2D line scan, or its lines cannot be told apart."""
FAILED_SIGMA_M = 0.5
"""The uncertainty reported when no axis could be found: wide enough that the free-space test
only reports what stands in open space."""


@dataclass(frozen=True)
class AxisEstimate:
    """axis_yz_m (2,), metres; sigma_m its 1-sigma uncertainty; uniformity the relative MAD of
    the steps there (0 for a perfect scanner); method "firing-order" | "slices" | "failed"."""

    axis_yz_m: tuple[float, float]
    sigma_m: float
    uniformity: float
    angle_increment_rad: float
    method: str
    windows: int


def _wrap(a: NDArray[np.float64]) -> NDArray[np.float64]:
    """``(a + pi) % (2 pi) - pi`` for differences of two angles in [-pi, pi] (so a + pi lies in
    [-pi, 3 pi]): there the remainder is a + pi, less 2 pi (exact) or plus 2 pi (rounded as %
    rounds it), and -0.0 becomes -pi either way. The same values, bit for bit, three times
    faster than the float remainder."""
    two_pi = 2 * np.pi
    v = a + np.pi
    np.subtract(v, two_pi, out=v, where=v >= two_pi)
    np.add(v, two_pi, out=v, where=v < 0)
    v -= np.pi
    return v


def _spread(
    steps: NDArray[np.float64], axis: int = -1
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Relative MAD and median of |steps| along ``axis`` (steps of 0 are ignored)."""
    s = np.abs(steps)
    s = np.where(s > 1e-9, s, np.nan)
    # Without NaNs nanmedian is median (the same partition and mean), minus its Python loop
    # over rows; and median is np.median's values, faster (tubewatch.scan.median).
    med = median if not np.isnan(s).any() else np.nanmedian
    m = med(s, axis=axis, keepdims=True)
    mad = med(np.abs(s - m), axis=axis, keepdims=True)
    m, mad = np.squeeze(m, axis), np.squeeze(mad, axis)
    return mad / np.maximum(m, 1e-12), m


def _blocks_in_order(yz: NDArray[np.float64], n: int, seed: int) -> NDArray[np.float64]:
    """(B, L, 2): blocks of consecutive points spread over the scan (file order), about n
    steps in all."""
    length = 40
    starts = np.random.default_rng(seed).integers(0, max(len(yz) - length, 1), n // length + 1)
    idx = starts[:, None] + np.arange(min(length, len(yz)))[None, :]
    blocks: NDArray[np.float64] = yz[idx]
    return blocks


def _pairs_in_order(
    yz: NDArray[np.float64], n: int, seed: int
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(a, b), each (M, 2): consecutive points of blocks spread over the scan (file order)."""
    blocks = _blocks_in_order(yz, n, seed)
    return blocks[:, :-1].reshape(-1, 2), blocks[:, 1:].reshape(-1, 2)


def _slices(
    points: NDArray[np.float64], spacing_m: float, n: int, seed: int
) -> list[NDArray[np.float64]]:
    """Thin cross-sections (K_i, 2) of about one scan line each, at random places along x."""
    x = points[:, 0]
    lo, hi = float(x.min()), float(x.max())
    if hi - lo < 3 * spacing_m:
        return []
    centres = np.random.default_rng(seed).uniform(lo + spacing_m, hi - spacing_m, n)
    order = np.argsort(x)
    xs = x[order]
    half = 0.2 * spacing_m
    out: list[NDArray[np.float64]] = []
    for xc in centres:
        a, b = np.searchsorted(xs, [xc - half, xc + half])
        if b - a >= 20:
            out.append(points[order[a:b], 1:])
    return out


def _pairs_sorted(
    slices: list[NDArray[np.float64]], c: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(a, b): neighbours in angle about c within each slice (the firing order, if c is right)."""
    a_list, b_list = [], []
    for q in slices:
        q = q[np.argsort(np.arctan2(q[:, 1] - c[1], q[:, 0] - c[0]))]
        a_list.append(q[:-1])
        b_list.append(q[1:])
    if not a_list:
        return np.zeros((0, 2)), np.zeros((0, 2))
    return np.concatenate(a_list), np.concatenate(b_list)


def _grid_costs(
    a: NDArray[np.float64], b: NDArray[np.float64], cands: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Relative spread of the steps a -> b (M, 2) about each candidate (K, 2): (K,)."""
    out = np.empty(len(cands))
    for start in range(0, len(cands), 64):
        c = cands[start : start + 64, None, :]
        step = _wrap(
            np.arctan2(b[None, :, 1] - c[..., 1], b[None, :, 0] - c[..., 0])
            - np.arctan2(a[None, :, 1] - c[..., 1], a[None, :, 0] - c[..., 0])
        )
        out[start : start + 64] = _spread(step, axis=1)[0]
    return out


def _grid_costs_in_order(
    blocks: NDArray[np.float64], cands: NDArray[np.float64]
) -> NDArray[np.float64]:
    """:func:`_grid_costs` of the pairs of :func:`_pairs_in_order` (its ``blocks`` (B, L, 2)):
    each point's angle is found once, not once as a step's start and again as the previous
    step's end (the same angles, the same steps in the same order)."""
    out = np.empty(len(cands))
    for start in range(0, len(cands), 64):
        c = cands[start : start + 64, None, None, :]
        ang = np.arctan2(blocks[None, :, :, 1] - c[..., 1], blocks[None, :, :, 0] - c[..., 0])
        step = _wrap(ang[:, :, 1:] - ang[:, :, :-1]).reshape(len(c), -1)
        out[start : start + 64] = _spread(step, axis=1)[0]
    return out


def _grid(
    cost: Callable[[NDArray[np.float64]], NDArray[np.float64]],
    lo: NDArray[np.float64],
    hi: NDArray[np.float64],
    n: int,
    rounds: int,
) -> NDArray[np.float64]:
    """Best of an n x n grid over [lo, hi], refined ``rounds`` times about the best cell."""
    centre, span = 0.5 * (lo + hi), hi - lo
    for _ in range(rounds):
        u = np.linspace(-0.5, 0.5, n)
        cands = np.stack(np.meshgrid(centre[0] + u * span[0], centre[1] + u * span[1]), -1)
        cands = cands.reshape(-1, 2)
        centre = cands[int(np.nanargmin(cost(cands)))]
        span = span * (3.0 / (n - 1))
    return centre


def _refine(
    a: NDArray[np.float64], b: NDArray[np.float64], c: NDArray[np.float64], iterations: int = 8
) -> tuple[NDArray[np.float64], float, float]:
    """Gauss-Newton on the unit steps: min over (c, d) of sum (|step_i(c)| - d)^2, the steps
    within 30 % of the median (drops and line ends excluded). Returns c, spread, increment."""
    for _ in range(iterations):
        da, db = a - c, b - c
        ra2, rb2 = np.sum(da**2, axis=1), np.sum(db**2, axis=1)
        step = _wrap(np.arctan2(db[:, 1], db[:, 0]) - np.arctan2(da[:, 1], da[:, 0]))
        sign = np.sign(median(step))
        s = sign * step
        m = float(median(s))
        inl = np.abs(s - m) < 0.3 * abs(m)
        if inl.sum() < 50:
            break
        # d atan2(q - c) / dc = (q_z - c_z, -(q_y - c_y)) / r^2
        ga = np.stack([da[:, 1], -da[:, 0]], axis=1) / ra2[:, None]
        gb = np.stack([db[:, 1], -db[:, 0]], axis=1) / rb2[:, None]
        J = np.hstack([sign * (gb - ga), -np.ones((len(s), 1))])[inl]
        r = (s - m)[inl]
        delta = np.linalg.lstsq(J, -r, rcond=None)[0]
        c = c + delta[:2]
        if np.hypot(*delta[:2]) < 1e-6:
            break
    u, med = _spread(
        _wrap(
            np.arctan2(b[:, 1] - c[1], b[:, 0] - c[0]) - np.arctan2(a[:, 1] - c[1], a[:, 0] - c[0])
        )
    )
    return c, float(u), float(med)


def estimate_axis(points: NDArray[np.floating], *, seed: int = 0) -> AxisEstimate:
    """The scanner's axis from a scan's points (N, 3), metres, in the order they were stored."""
    pts = np.asarray(points, dtype=np.float64)
    finite = finite_rows(pts)
    if not finite.all():  # a copy only where there is something to drop
        pts = pts[finite]
    if len(pts) < 1000:
        return AxisEstimate((0.0, 0.0), FAILED_SIGMA_M, np.inf, 0.0, "failed", 0)
    yz = pts[:, 1:]
    # Column by column: a reduction over axis 0 of the strided (N, 2) view is ten times slower.
    lo = np.array([yz[:, 0].min(), yz[:, 1].min()])
    hi = np.array([yz[:, 0].max(), yz[:, 1].max()])
    blocks = _blocks_in_order(yz, 3000, seed)
    c = _grid(lambda k: _grid_costs_in_order(blocks, k), lo, hi, 17, 3)
    a, b = _pairs_in_order(yz, 20000, seed + 1)
    c, uniformity, step = _refine(a, b, c)
    method = "firing-order"
    slices: list[NDArray[np.float64]] = []
    if not uniformity <= MAX_UNIFORMITY:
        slices = _slices(pts, estimate_line_spacing(pts), 60, seed)
        coarse = slices[:15]

        def sorted_costs(k: NDArray[np.float64]) -> NDArray[np.float64]:
            return np.array([_grid_costs(*_pairs_sorted(coarse, ci), ci[None])[0] for ci in k])

        c2 = _grid(sorted_costs, lo, hi, 13, 3)
        c2, u2, s2 = _refine(*_pairs_sorted(slices, c2), c2)
        if u2 < uniformity or not np.isfinite(uniformity):
            c, uniformity, step, method = c2, u2, s2, "slices"
    if not uniformity <= MAX_UNIFORMITY:
        return AxisEstimate(
            (float(c[0]), float(c[1])), FAILED_SIGMA_M, uniformity, step, "failed", 0
        )
    sigma, windows = _window_scatter(pts, c, method, slices, seed)
    return AxisEstimate((float(c[0]), float(c[1])), sigma, uniformity, step, method, windows)


def _window_scatter(
    pts: NDArray[np.float64],
    c: NDArray[np.float64],
    method: str,
    slices: list[NDArray[np.float64]],
    seed: int,
) -> tuple[float, int]:
    """Uncertainty of the axis: the scatter of estimates in windows along the scan, each refined
    from the whole-scan estimate, over the root of their number (at least 0.2 mm). A mover that
    rolls moves its axis, and then the scatter shows it."""
    k = 6
    found = []
    # The windows of np.array_split(points, k): the first len % k one point longer.
    each, extra = divmod(len(pts), k)
    bounds = [i * each + min(i, extra) for i in range(k + 1)]
    for i in range(k):
        if method == "firing-order":
            # A view of the window, not a copy of it.
            a, b = _pairs_in_order(pts[bounds[i] : bounds[i + 1], 1:], 4000, seed + i)
        else:
            part = slices[i::k]
            a, b = _pairs_sorted(part, c)
        if len(a) < 200:
            continue
        w, u, _ = _refine(a, b, c.copy())
        if u <= MAX_UNIFORMITY:
            found.append(w)
    if len(found) < 2:
        return 0.01, len(found)
    f = np.asarray(found)
    rms = float(np.sqrt(np.mean(np.sum((f - c) ** 2, axis=1))))
    return max(rms / np.sqrt(len(f)), 2e-4), len(f)


def estimate_geometry(cloud: PointCloud, *, seed: int = 0) -> ScannerGeometry:
    """The ScannerGeometry of a cloud whose scanner nobody stated (source ``estimated``)."""
    est = estimate_axis(cloud.points, seed=seed)
    if est.method == "failed":
        note = (
            f"scanner axis could not be estimated (steps spread {est.uniformity:.3f}): the "
            f"free-space test is widened by {FAILED_SIGMA_M:g} m"
        )
    else:
        note = (
            f"scanner axis estimated from {est.method} angular steps (spread "
            f"{est.uniformity:.4f}, {est.windows} windows agree within "
            f"{est.sigma_m * 1000:.1f} mm)"
        )
    return ScannerGeometry(
        axis_yz_m=est.axis_yz_m,
        axis_sigma_m=est.sigma_m,
        source="estimated",
        angle_increment_deg=float(np.degrees(est.angle_increment_rad)) or None,
        notes=(note,),
    )
