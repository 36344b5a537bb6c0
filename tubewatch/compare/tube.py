"""Tube geometry from the reference: centreline, gradient, cross-sections, clearance envelope.

The seed paper's system reports "tube infrastructure information including gradients" (Sec. 2).
Per chainage step we fit a circle to the cross-section's wall points (Kasa's algebraic fit,
trimmed iteratively so fixtures do not bend it); its centre traces the centreline, whose slope
in z is the gradient. Ovality is (D_max - D_min) / D_mean over angular sectors of the radius
about that centre. A vehicle envelope, a circle in the cross-section, must stay empty: any point
inside it is a critical anomaly whatever the reference says.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict


class EnvelopeParams(BaseModel):
    """The vehicle's clearance envelope: a circle in the cross-section, metres, segment frame."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    centre_yz_m: tuple[float, float] = (0.0, 0.0)
    radius_m: float = 1.0


class TubeParams(BaseModel):
    """Cross-section analysis settings."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    step_m: float = 1.0
    """Chainage step of the profiles."""
    sectors: int = 36
    min_points: int = 200
    envelope: EnvelopeParams | None = None
    """None: no envelope check."""
    envelope_min_points: int = 5
    """Points inside the envelope needed to raise an intrusion (one stray return is noise)."""


@dataclass(frozen=True, eq=False)
class TubeProfile:
    """Per-step geometry of the reference. Arrays have one entry per step (NaN where unfit).

    chainage_m: (S,) step centres in the tube's chainage.  centre_yz_m: (S, 2).
    diameter_m, ovality: (S,).  gradient_percent: (S,) slope of the centreline's z.
    fit_rms_m: (S,) RMS radial residual of the circle fit (large: not a circular tube).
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

    def summary(self) -> dict:
        def stat(a: NDArray[np.float64]) -> dict:
            ok = np.isfinite(a)
            if not ok.any():
                return {"mean": None, "min": None, "max": None}
            return {
                "mean": float(a[ok].mean()),
                "min": float(a[ok].min()),
                "max": float(a[ok].max()),
            }

        return {
            "steps": int(len(self.chainage_m)),
            "step_m": float(np.diff(self.chainage_m).mean()) if len(self.chainage_m) > 1 else None,
            "gradient_percent": self.mean_gradient_percent,
            "diameter_m": stat(self.diameter_m),
            "ovality": stat(self.ovality),
            "circle_fit_rms_m": stat(self.fit_rms_m),
            "envelope_points": self.envelope_points,
            "min_clearance_m": self.min_clearance_m,
        }

    def to_json_dict(self) -> dict:
        def clean(a: NDArray[np.float64]) -> list:
            return [None if not np.isfinite(v) else float(v) for v in np.ravel(a)]

        return {
            "summary": self.summary(),
            "chainage_m": clean(self.chainage_m),
            "centre_y_m": clean(self.centre_yz_m[:, 0]),
            "centre_z_m": clean(self.centre_yz_m[:, 1]),
            "diameter_m": clean(self.diameter_m),
            "ovality": clean(self.ovality),
            "gradient_percent": clean(self.gradient_percent),
        }


def fit_circle(
    yz: NDArray[np.float64], iterations: int = 4
) -> tuple[NDArray[np.float64], float, NDArray[np.bool_]]:
    """Trimmed algebraic circle fit of points (N, 2): centre (2,), radius, inlier mask (N,)."""
    inl = np.ones(len(yz), dtype=bool)
    centre, radius = yz.mean(axis=0), 0.0
    for _ in range(iterations):
        p = yz[inl]
        A = np.column_stack([2 * p, np.ones(len(p))])
        b = (p**2).sum(axis=1)
        sol, *_ = np.linalg.lstsq(A, b, rcond=None)
        centre = sol[:2]
        radius = float(np.sqrt(max(sol[2] + centre @ centre, 0.0)))
        res = np.linalg.norm(yz - centre, axis=1) - radius
        # Wall points lie on the circle; fixtures sit inside it. Keep the outer shell.
        mad = 1.4826 * float(np.median(np.abs(res[inl]))) + 1e-4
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
    pts = pts[np.isfinite(pts).all(axis=1)]
    x0, x1 = float(pts[:, 0].min()), float(pts[:, 0].max())
    n_steps = max(1, int(np.floor((x1 - x0) / params.step_m)))
    edges = x0 + np.arange(n_steps + 1) * (x1 - x0) / n_steps
    step = np.clip(np.searchsorted(edges, pts[:, 0], side="right") - 1, 0, n_steps - 1)
    order = np.argsort(step, kind="stable")
    bounds = np.searchsorted(step[order], np.arange(n_steps + 1))
    centres = np.full((n_steps, 2), np.nan)
    diam = np.full(n_steps, np.nan)
    oval = np.full(n_steps, np.nan)
    rms = np.full(n_steps, np.nan)
    for s in range(n_steps):
        sel = order[bounds[s] : bounds[s + 1]]
        if len(sel) < params.min_points:
            continue
        yz = pts[sel, 1:]
        if len(yz) > 20000:
            yz = yz[:: len(yz) // 20000]
        c, r, inl = fit_circle(yz)
        res = np.linalg.norm(yz[inl] - c, axis=1) - r
        centres[s], diam[s], rms[s] = c, 2 * r, float(np.sqrt(np.mean(res**2)))
        ang = np.arctan2(yz[inl, 1] - c[1], yz[inl, 0] - c[0])
        rad = np.linalg.norm(yz[inl] - c, axis=1)
        sector = np.floor((ang + np.pi) / (2 * np.pi) * params.sectors).astype(int) % params.sectors
        cnt = np.bincount(sector, minlength=params.sectors)
        mean_r = np.bincount(sector, weights=rad, minlength=params.sectors) / np.maximum(cnt, 1)
        # Opposite sectors give diameters; ovality compares the largest and smallest.
        half = params.sectors // 2
        d = mean_r[:half] + mean_r[half : 2 * half]
        okd = (cnt[:half] > 10) & (cnt[half : 2 * half] > 10)
        if okd.sum() >= 3:
            oval[s] = float((d[okd].max() - d[okd].min()) / d[okd].mean())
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
    )


def envelope_intrusions(
    points: NDArray[np.floating], envelope: EnvelopeParams
) -> NDArray[np.bool_]:
    """(N,) True for points (N, 3) inside the vehicle envelope."""
    c = np.asarray(envelope.centre_yz_m)
    return np.linalg.norm(np.asarray(points)[:, 1:3] - c, axis=1) < envelope.radius_m


def min_clearance(points: NDArray[np.floating], envelope: EnvelopeParams) -> float:
    """Smallest distance (m) from the envelope's edge to any point outside it (negative inside)."""
    c = np.asarray(envelope.centre_yz_m)
    d = np.linalg.norm(np.asarray(points)[:, 1:3] - c, axis=1) - envelope.radius_m
    return float(d.min()) if len(d) else float("nan")
