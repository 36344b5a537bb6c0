"""Tube geometry from the reference: centreline, gradient, cross-sections, clearance envelope.

The seed paper's system reports "tube infrastructure information including gradients" (Sec. 2).
Per chainage step we fit a circle to the cross-section's wall points (Kasa's algebraic fit,
trimmed iteratively so fixtures do not bend it); its centre traces the centreline, whose slope
in z is the gradient. Ovality is (D_max - D_min) / D_mean over angular sectors of the radius
about that centre. A vehicle envelope, a circle in the cross-section, must stay empty: any point
inside it is a critical anomaly whatever the reference says.

Not every section is round: a corridor is a box. Each step is also fitted with an axis-aligned
rectangle (each side the median of the points nearest to it, sides the scan did not cover left
out), and the step is circular or rectangular by whichever fit's median residual is less than
half the other's. The profile takes the section most steps have; diameter and ovality are
reported for circular sections only, width and height (where both opposite sides were seen) for
rectangular ones, and a rectangular section's centreline follows its floor (its ceiling if the
floor was not seen).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TypedDict

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict

from tubewatch.scan.median import median
from tubewatch.scan.types import finite_rows


class EnvelopeParams(BaseModel):
    """The vehicle's clearance envelope: a circle in the cross-section, metres, segment frame."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    centre_yz_m: tuple[float, float] = (0.0, 0.0)
    radius_m: float = 1.0


class TubeParams(BaseModel):
    """Cross-section analysis settings."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    side_inlier_m: float = 0.05
    """Points this close to a side of the rectangle fit lie on it (fixtures stand farther out)."""

    step_m: float = 1.0
    """Chainage step of the profiles."""
    sectors: int = 36
    min_points: int = 200
    envelope: EnvelopeParams | None = None
    """None: no envelope check."""
    envelope_min_points: int = 5
    """Points inside the envelope needed to raise an intrusion (one stray return is noise)."""


class Stat(TypedDict):
    """Mean, min and max of a per-step quantity over the steps where it was fitted (None: none)."""

    mean: float | None
    min: float | None
    max: float | None


class TubeSummary(TypedDict):
    """:meth:`TubeProfile.summary`: the profile in a few numbers (metres, percent)."""

    section: str
    width_m: Stat
    height_m: Stat
    steps: int
    step_m: float | None
    gradient_percent: float
    diameter_m: Stat
    ovality: Stat
    circle_fit_rms_m: Stat
    envelope_points: int
    min_clearance_m: float | None


class TubeProfileJSON(TypedDict):
    """:meth:`TubeProfile.to_json_dict`: the summary and every step (None where unfit)."""

    summary: TubeSummary
    section: str
    width_m: list[float | None]
    height_m: list[float | None]
    chainage_m: list[float | None]
    centre_y_m: list[float | None]
    centre_z_m: list[float | None]
    diameter_m: list[float | None]
    ovality: list[float | None]
    gradient_percent: list[float | None]


@dataclass(frozen=True, eq=False)
class TubeProfile:
    """Per-step geometry of the reference. Arrays have one entry per step (NaN where unfit).

    chainage_m: (S,) step centres in the tube's chainage.  centre_yz_m: (S, 2).
    diameter_m, ovality: (S,).  gradient_percent: (S,) slope of the centreline's z.
    fit_rms_m: (S,) RMS radial residual of the circle fit (large: not a circular tube).
    section: "circular", "rectangular" or "unknown": what most steps are. diameter_m and ovality
        are NaN unless circular; width_m and height_m: (S,), NaN unless rectangular (and where
        a pair of opposite sides was not seen).
    """

    chainage_m: NDArray[np.float64]
    centre_yz_m: NDArray[np.float64]
    diameter_m: NDArray[np.float64]
    ovality: NDArray[np.float64]
    gradient_percent: NDArray[np.float64]
    fit_rms_m: NDArray[np.float64]
    mean_gradient_percent: float
    envelope_points: int = 0
    min_clearance_m: float | None = None
    section: str = "circular"
    width_m: NDArray[np.float64] | None = None
    height_m: NDArray[np.float64] | None = None

    def _sides(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        empty = np.full(len(self.chainage_m), np.nan)
        return (
            self.width_m if self.width_m is not None else empty,
            self.height_m if self.height_m is not None else empty,
        )

    def summary(self) -> TubeSummary:
        def stat(a: NDArray[np.float64]) -> Stat:
            ok = np.isfinite(a)
            if not ok.any():
                return {"mean": None, "min": None, "max": None}
            return {
                "mean": float(a[ok].mean()),
                "min": float(a[ok].min()),
                "max": float(a[ok].max()),
            }

        width, height = self._sides()
        return {
            "section": self.section,
            "width_m": stat(width),
            "height_m": stat(height),
            "steps": int(len(self.chainage_m)),
            "step_m": float(np.diff(self.chainage_m).mean()) if len(self.chainage_m) > 1 else None,
            "gradient_percent": self.mean_gradient_percent,
            "diameter_m": stat(self.diameter_m),
            "ovality": stat(self.ovality),
            "circle_fit_rms_m": stat(self.fit_rms_m),
            "envelope_points": self.envelope_points,
            "min_clearance_m": self.min_clearance_m,
        }

    def to_json_dict(self) -> TubeProfileJSON:
        def clean(a: NDArray[np.float64]) -> list[float | None]:
            return [None if not np.isfinite(v) else float(v) for v in np.ravel(a)]

        width, height = self._sides()
        return {
            "summary": self.summary(),
            "section": self.section,
            "width_m": clean(width),
            "height_m": clean(height),
            "chainage_m": clean(self.chainage_m),
            "centre_y_m": clean(self.centre_yz_m[:, 0]),
            "centre_z_m": clean(self.centre_yz_m[:, 1]),
            "diameter_m": clean(self.diameter_m),
            "ovality": clean(self.ovality),
            "gradient_percent": clean(self.gradient_percent),
        }


def _row_norms(d: NDArray[np.float64]) -> NDArray[np.float64]:
    """``np.linalg.norm(d, axis=1)`` of rows (N, 2): the same squares, summed in the same
    order, column by column (numpy's reduction over rows of two is several times slower)."""
    sq = d * d
    norms: NDArray[np.float64] = np.sqrt(sq[:, 0] + sq[:, 1])
    return norms


def fit_circle(
    yz: NDArray[np.float64], iterations: int = 4
) -> tuple[NDArray[np.float64], float, NDArray[np.bool_]]:
    """Trimmed algebraic circle fit of points (N, 2): centre (2,), radius, inlier mask (N,)."""
    inl = np.ones(len(yz), dtype=bool)
    centre, radius = yz.mean(axis=0), 0.0
    for _ in range(iterations):
        p = yz[inl]
        A = np.column_stack([2 * p, np.ones(len(p))])
        b = p[:, 0] ** 2 + p[:, 1] ** 2  # (p**2).sum(axis=1), column by column
        sol, *_ = np.linalg.lstsq(A, b, rcond=None)
        centre = sol[:2]
        radius = float(np.sqrt(max(sol[2] + centre @ centre, 0.0)))
        res = _row_norms(yz - centre) - radius
        # Wall points lie on the circle; fixtures sit inside it. Keep the outer shell.
        mad = 1.4826 * float(median(np.abs(res[inl]))) + 1e-4
        inl = np.abs(res) < max(3 * mad, 0.01)
    return centre, radius, inl


def analyse_tube(
    points: NDArray[np.floating],
    params: TubeParams = TubeParams(),
    *,
    chainage_origin_m: float = 0.0,
) -> TubeProfile:
    """Profiles of the reference cloud (N, 3), metres, segment-local frame."""
    pts = np.asarray(points, dtype=np.float64)
    finite = finite_rows(pts)
    if not finite.all():  # a copy only where there is something to drop
        pts = pts[finite]
    x0, x1 = float(pts[:, 0].min()), float(pts[:, 0].max())
    n_steps = max(1, int(np.floor((x1 - x0) / params.step_m)))
    edges = x0 + np.arange(n_steps + 1) * (x1 - x0) / n_steps
    step = np.searchsorted(edges, pts[:, 0], side="right")
    step -= 1
    np.clip(step, 0, n_steps - 1, out=step)
    # A stable sort is one order whatever the key's dtype: on 16-bit keys numpy's is a radix
    # sort (the steps are few), several times faster than on int64 ones. Each step's bounds
    # are the counts of the steps before it, which is where searchsorted finds them.
    key = step.astype(np.uint16) if n_steps <= 1 << 16 else step
    order = np.argsort(key, kind="stable")
    del key
    bounds = np.concatenate([[0], np.cumsum(np.bincount(step, minlength=n_steps))])
    del step
    # Each step's points, thinned before gathering (the same points), copied out of the order
    # so that it goes now: (N,) intp, 48 MB a 6 M-point scan, held through the fits below
    # (beside detection's peak) for the few thousand indices they read. None: too few points.
    picks: list[NDArray[np.intp] | None] = []
    for s in range(n_steps):
        part = order[bounds[s] : bounds[s + 1]]
        if len(part) < params.min_points:
            picks.append(None)
            continue
        if len(part) > 20000:
            part = part[:: len(part) // 20000]
        picks.append(part.copy())
    del order, part  # the last slice is a view of the order: it would keep it
    centres = np.full((n_steps, 2), np.nan)
    diam = np.full(n_steps, np.nan)
    oval = np.full(n_steps, np.nan)
    rms = np.full(n_steps, np.nan)
    width = np.full(n_steps, np.nan)
    height = np.full(n_steps, np.nan)
    box_centres = np.full((n_steps, 2), np.nan)
    shapes = np.full(n_steps, "", dtype=object)
    for s, sel in enumerate(picks):
        if sel is None:
            continue
        yz = pts[sel, 1:]
        c, r, inl = fit_circle(yz)
        # Every point's distance from the centre, once: row by row the inliers' are the same.
        dist = _row_norms(yz - c)
        rad = dist[inl]
        res = rad - r
        centres[s], diam[s], rms[s] = c, 2 * r, float(np.sqrt(np.mean(res**2)))
        ang = np.arctan2(yz[inl, 1] - c[1], yz[inl, 0] - c[0])
        sector = np.floor((ang + np.pi) / (2 * np.pi) * params.sectors).astype(int) % params.sectors
        cnt = np.bincount(sector, minlength=params.sectors)
        mean_r = np.bincount(sector, weights=rad, minlength=params.sectors) / np.maximum(cnt, 1)
        # Opposite sectors give diameters; ovality compares the largest and smallest.
        half = params.sectors // 2
        d = mean_r[:half] + mean_r[half : 2 * half]
        okd = (cnt[:half] > 10) & (cnt[half : 2 * half] > 10)
        if okd.sum() >= 3:
            oval[s] = float((d[okd].max() - d[okd].min()) / d[okd].mean())
        box = fit_rectangle(yz, params.side_inlier_m)
        circle_residual = float(median(np.abs(dist - r)))
        shapes[s] = section_of(circle_residual, box.median_residual_m)
        y_lo, y_hi, z_lo, z_hi = box.sides_m
        width[s], height[s] = y_hi - y_lo, z_hi - z_lo
        floor_or_ceiling = z_lo if np.isfinite(z_lo) else z_hi
        box_centres[s] = (0.5 * (y_lo + y_hi), floor_or_ceiling)
    fitted = [str(v) for v in shapes if v]
    section = max(set(fitted), key=fitted.count) if fitted else "unknown"
    if fitted and fitted.count(section) < 0.6 * len(fitted):
        section = "unknown"
    if section == "rectangular":
        centres = box_centres
        diam[:] = np.nan
        oval[:] = np.nan
    else:
        width[:] = np.nan
        height[:] = np.nan
        if section == "unknown":
            diam[:] = np.nan
            oval[:] = np.nan
    mid = 0.5 * (edges[:-1] + edges[1:])
    grad = np.full(n_steps, np.nan)
    ok = np.isfinite(centres[:, 1])
    if ok.sum() >= 2:
        grad[ok] = 100 * np.gradient(centres[ok, 1], mid[ok])
        slope = np.polyfit(mid[ok], centres[ok, 1], 1)[0]
        mean_grad = float(100 * slope)
    else:
        mean_grad = float("nan")
    return TubeProfile(
        chainage_m=mid + chainage_origin_m,
        centre_yz_m=centres,
        diameter_m=diam,
        ovality=oval,
        gradient_percent=grad,
        fit_rms_m=rms,
        mean_gradient_percent=mean_grad,
        section=section,
        width_m=width,
        height_m=height,
    )


@dataclass(frozen=True)
class RectangleFit:
    """An axis-aligned rectangle through a cross-section's walls.

    sides_m: (y_lo, y_hi, z_lo, z_hi), metres; NaN for a side the points do not cover.
    median_residual_m: median distance of all points to their nearest side.
    """

    sides_m: tuple[float, float, float, float]
    median_residual_m: float


def fit_rectangle(
    yz: NDArray[np.float64], inlier_m: float = 0.05, iterations: int = 4
) -> RectangleFit:
    """Fit the sides of a box section to points (N, 2): each side is the median coordinate of
    the points nearest to it within ``inlier_m``; a side whose points cover less than half of
    the span between the two sides across it (10 bins) was not seen, and is NaN."""
    sides = np.concatenate([np.quantile(yz, [0.02, 0.98], axis=0).T.ravel()])  # y lo hi z lo hi
    axis_of = (0, 0, 1, 1)
    for _ in range(iterations):
        dist = np.stack([np.abs(yz[:, axis_of[k]] - sides[k]) for k in range(4)], axis=1)
        dist[:, ~np.isfinite(sides)] = np.inf
        nearest = np.argmin(dist, axis=1)
        on_side = dist[np.arange(len(yz)), nearest] < inlier_m
        for k in range(4):
            if not np.isfinite(sides[k]):
                continue
            sel = on_side & (nearest == k)
            across = 1 - axis_of[k]
            lo, hi = sides[2 * across], sides[2 * across + 1]
            if not (np.isfinite(lo) and np.isfinite(hi)) or sel.sum() < 20:
                sides[k] = np.nan if sel.sum() < 20 else float(median(yz[sel, axis_of[k]]))
                continue
            bins = np.floor((yz[sel, across] - lo) / max(hi - lo, 1e-6) * 10).astype(int)
            covered = len(np.unique(bins[(bins >= 0) & (bins < 10)]))
            sides[k] = float(median(yz[sel, axis_of[k]])) if covered >= 5 else np.nan
    dist = np.stack([np.abs(yz[:, axis_of[k]] - sides[k]) for k in range(4)], axis=1)
    dist[:, ~np.isfinite(sides)] = np.inf
    nearest_m = dist.min(axis=1)
    residual = float(median(nearest_m)) if np.isfinite(nearest_m).any() else float("inf")
    y_lo, y_hi, z_lo, z_hi = (float(v) for v in sides)
    return RectangleFit((y_lo, y_hi, z_lo, z_hi), residual)


def section_of(circle_residual_m: float, rectangle_residual_m: float) -> str:
    """ "circular" or "rectangular" when that fit's median residual is under half the other's,
    else "unknown"."""
    if circle_residual_m < 0.5 * rectangle_residual_m:
        return "circular"
    if rectangle_residual_m < 0.5 * circle_residual_m:
        return "rectangular"
    return "unknown"


def envelope_intrusions(
    points: NDArray[np.floating], envelope: EnvelopeParams
) -> NDArray[np.bool_]:
    """(N,) True for points (N, 3) inside the vehicle envelope."""
    c = np.asarray(envelope.centre_yz_m)
    inside: NDArray[np.bool_] = (
        np.linalg.norm(np.asarray(points)[:, 1:3] - c, axis=1) < envelope.radius_m
    )
    return inside


def min_clearance(points: NDArray[np.floating], envelope: EnvelopeParams) -> float:
    """Smallest distance (m) from the envelope's edge to any point outside it (negative inside)."""
    c = np.asarray(envelope.centre_yz_m)
    d = np.linalg.norm(np.asarray(points)[:, 1:3] - c, axis=1) - envelope.radius_m
    return float(d.min()) if len(d) else float("nan")
