"""How the viewer draws what the API returned: which points, in which colour, with which outlines.

Nothing here measures or detects: deviations, anomaly labels and boxes all come from the API
(the worker's viewer NPZ and the anomaly rows). This module only picks points for the screen
(an even overview plus full resolution around anomalies), maps values to colours and turns
boxes, envelopes and chainages into line segments and label positions. Coordinates are the
viewer NPZ's: float32 metres, local to the segment's reference origin.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

# The seed paper's Fig. 15: reference blue, comparison green, anomalies red.
BLUE = (0, 64, 255)
GREEN = (0, 200, 0)
RED = (255, 0, 0)
BOX = (255, 150, 0)
ENVELOPE = (170, 0, 220)
BELOW_THRESHOLD = (150, 150, 150)
NO_SUPPORT = (90, 90, 90)

DEVIATION_SCALE_MM = 50.0
"""The colour map is fixed at +/- 50 mm (clipped beyond), so pictures compare across runs."""
# Signed deviation (mm) -> colour, a diverging map (ColorBrewer RdYlBu, reversed).
DEVIATION_STOPS_MM = (-50.0, -25.0, 0.0, 25.0, 50.0)
DEVIATION_COLOURS = ((49, 54, 149), (116, 173, 209), (255, 255, 191), (244, 109, 67), (165, 0, 38))


@dataclass(frozen=True)
class Cloud:
    """One cloud as drawn: points (N, 3) float32, deviation_m (N,) float32 (NaN: no support),
    labels (N,) int32 (anomaly index or -1)."""

    points: NDArray[np.float32]
    deviation_m: NDArray[np.float32]
    labels: NDArray[np.int32]

    def __post_init__(self) -> None:
        n = len(self.points)
        if self.points.ndim != 2 or self.points.shape[1] != 3:
            raise ValueError(f"points must have shape (N, 3), got {self.points.shape}")
        if self.deviation_m.shape != (n,) or self.labels.shape != (n,):
            raise ValueError(
                f"deviation_m {self.deviation_m.shape} and labels {self.labels.shape} "
                f"must have shape ({n},)"
            )

    def take(self, index: NDArray[np.intp] | NDArray[np.bool_]) -> Cloud:
        return Cloud(self.points[index], self.deviation_m[index], self.labels[index])


def near_boxes(
    points: NDArray[np.float32],
    boxes_min: NDArray[np.floating],
    boxes_max: NDArray[np.floating],
    margin_m: float,
) -> NDArray[np.bool_]:
    """Which points (N, 3) lie within ``margin_m`` of any of the boxes (K, 3), (K, 3)."""
    near = np.zeros(len(points), dtype=bool)
    for lo, hi in zip(np.asarray(boxes_min), np.asarray(boxes_max), strict=True):
        # A coarse x test first: the tube is long and the boxes are short.
        cand = np.flatnonzero(
            (points[:, 0] >= lo[0] - margin_m) & (points[:, 0] <= hi[0] + margin_m)
        )
        p = points[cand]
        inside = np.all((p >= lo - margin_m) & (p <= hi + margin_m), axis=1)
        near[cand[inside]] = True
    return near


def level_of_detail(
    cloud: Cloud,
    boxes_min: NDArray[np.floating],
    boxes_max: NDArray[np.floating],
    max_overview: int,
    margin_m: float = 0.5,
    seed: int = 0,
) -> NDArray[np.intp]:
    """Indices of the points to send to the browser, sorted: every anomaly point and every
    point within ``margin_m`` of an anomaly box, plus an even random subsample of the rest of
    at most ``max_overview`` points (fixed seed: the same picture every time)."""
    keep = (cloud.labels >= 0) | near_boxes(cloud.points, boxes_min, boxes_max, margin_m)
    rest = np.flatnonzero(~keep)
    if len(rest) > max_overview:
        rest = np.random.default_rng(seed).choice(rest, size=max_overview, replace=False)
    return np.sort(np.concatenate([np.flatnonzero(keep), rest]))


def deviation_colours(deviation_m: NDArray[np.floating], threshold_m: float) -> NDArray[np.uint8]:
    """Colours (N, 3) uint8 of signed deviations on the fixed scale; points with |deviation|
    below ``threshold_m`` are grey, points without support dark grey."""
    d_mm = np.asarray(deviation_m, dtype=np.float64) * 1000.0
    out = np.empty((len(d_mm), 3), dtype=np.uint8)
    stops = np.asarray(DEVIATION_STOPS_MM)
    table = np.asarray(DEVIATION_COLOURS, dtype=np.float64)
    clipped = np.clip(np.nan_to_num(d_mm, nan=0.0), stops[0], stops[-1])
    for c in range(3):
        out[:, c] = np.round(np.interp(clipped, stops, table[:, c])).astype(np.uint8)
    finite = np.isfinite(d_mm)
    out[finite & (np.abs(d_mm) < threshold_m * 1000.0)] = BELOW_THRESHOLD
    out[~finite] = NO_SUPPORT
    return out


def colour_bar_html(threshold_m: float) -> str:
    """The fixed, labelled scale of :func:`deviation_colours` as a small HTML block."""
    stops = ", ".join(
        f"rgb{c} {100 * (s - DEVIATION_STOPS_MM[0]) / (2 * DEVIATION_SCALE_MM):.0f}%"
        for s, c in zip(DEVIATION_STOPS_MM, DEVIATION_COLOURS, strict=True)
    )
    ticks = "".join(
        f'<span style="flex:1;text-align:center">{s:+.0f}</span>' for s in DEVIATION_STOPS_MM
    )
    return (
        '<div style="font-size:0.75em;padding:0 0.5em">'
        f'<div style="height:12px;border-radius:2px;background:linear-gradient(90deg, {stops})">'
        "</div>"
        f'<div style="display:flex">{ticks}</div>'
        f"<div>signed deviation [mm], clipped at &plusmn;{DEVIATION_SCALE_MM:.0f}; grey: below "
        f"{1000 * threshold_m:.0f} mm; dark grey: no support</div></div>"
    )


def box_edges(lo: NDArray[np.floating], hi: NDArray[np.floating]) -> NDArray[np.float32]:
    """The 12 edges of an axis-aligned box as segments (12, 2, 3)."""
    lo, hi = np.asarray(lo, dtype=np.float32), np.asarray(hi, dtype=np.float32)
    corners = np.array(
        [[(hi if (i >> k) & 1 else lo)[k] for k in range(3)] for i in range(8)], dtype=np.float32
    )
    pairs = [(i, i | (1 << k)) for i in range(8) for k in range(3) if not (i >> k) & 1]
    return np.stack([corners[[a, b]] for a, b in pairs])


def envelope_outline(
    centre_yz_m: tuple[float, float],
    radius_m: float,
    x_range_m: tuple[float, float],
    ring_every_m: float = 2.0,
    sides: int = 48,
) -> NDArray[np.float32]:
    """The clearance envelope (a circle in the cross-section, along x) as segments (S, 2, 3):
    rings every ``ring_every_m`` and at both ends, and four lines along the tube."""
    x0, x1 = x_range_m
    n_rings = max(2, int(np.floor((x1 - x0) / ring_every_m)) + 1)
    xs = np.linspace(x0, x1, n_rings)
    angles = np.linspace(0.0, 2 * np.pi, sides + 1)
    cy, cz = centre_yz_m
    ring = np.column_stack([cy + radius_m * np.cos(angles), cz + radius_m * np.sin(angles)])
    segs = []
    for x in xs:
        p = np.column_stack([np.full(len(ring), x), ring])
        segs.append(np.stack([p[:-1], p[1:]], axis=1))
    for a in (0.0, 0.5 * np.pi, np.pi, 1.5 * np.pi):
        y, z = cy + radius_m * np.cos(a), cz + radius_m * np.sin(a)
        segs.append(np.array([[[x0, y, z], [x1, y, z]]]))
    return np.concatenate(segs).astype(np.float32)


def chainage_ticks(
    x_range_m: tuple[float, float], offset_m: float, max_ticks: int = 12
) -> list[tuple[float, float]]:
    """(local x, tube chainage) at round chainages (1, 2, 5 x 10^k m) within the range."""
    x0, x1 = x_range_m
    span = max(x1 - x0, 1e-6)
    step = 1.0
    for candidate in (10.0**k * m for k in range(-1, 6) for m in (1.0, 2.0, 5.0)):
        step = candidate
        if span / candidate <= max_ticks:
            break
    first = np.ceil((x0 + offset_m) / step) * step
    chainages = np.arange(first, x1 + offset_m + 1e-9, step)
    return [(float(c - offset_m), float(c)) for c in chainages]


def camera_for_box(
    lo: NDArray[np.floating],
    hi: NDArray[np.floating],
    axis_yz: tuple[float, float],
    distance_m: float = 1.5,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Camera position and look-at point that frame an anomaly box from up the tube, the camera
    on the tube's axis (``axis_yz``) so that it stays inside a closed tube."""
    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    centre = 0.5 * (lo + hi)
    reach = max(distance_m, 2.0 * float(np.max(hi - lo)))
    return np.array([centre[0] - reach, axis_yz[0], axis_yz[1]]), centre


def camera_for_overview(
    lo: NDArray[np.floating], hi: NDArray[np.floating]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Camera position and look-at point for the whole segment: inside the tube at its start,
    a little above the axis, looking down the tube. A tube is closed, so any view from outside
    shows only the outside of its wall."""
    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    centre = 0.5 * (lo + hi)
    height = float(hi[2] - lo[2])
    position = np.array([lo[0] - 0.5, centre[1], centre[2] + 0.15 * height])
    look_at = np.array([hi[0], centre[1], centre[2] - 0.1 * height])
    return position, look_at


def camera_from_above(
    lo: NDArray[np.floating], hi: NDArray[np.floating]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Camera position and look-at point that show the whole segment from above one side
    (for open scenes such as a corridor without a ceiling)."""
    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    centre = 0.5 * (lo + hi)
    length = float(hi[0] - lo[0])
    return centre + np.array([-0.1 * length, -0.5 * length, 0.5 * length]), centre
