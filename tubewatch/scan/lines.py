"""Scan lines: a 2D scanner on a mover samples the tube's axis line by line."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.ndimage import gaussian_filter1d

from tubewatch.scan.median import median

LINE_SPACING_POINTS = 600_000
"""Points of a scan :func:`estimate_line_spacing` looks at."""


def line_spacing_sample(n: int) -> NDArray[np.int64] | None:
    """The rows of a scan of n points that :func:`estimate_line_spacing` looks at (None: all):
    its estimate of ``points[sample]`` is its estimate of ``points``."""
    if n <= LINE_SPACING_POINTS:
        return None
    return np.random.default_rng(7).integers(0, n, LINE_SPACING_POINTS)


LINE_COMB_MIN = 200.0
"""Least comb strength (the spectrum's peak over its median in the band) of a cross-section
line scan. Measured: 45,000 to 3.6e8 on the simulator's and the independent simulator's line
scans of 8-24 m; 370 on 12 lines 18 cm apart; 43 and 65 on the two scans of the real 3D
LiDAR pair (small_gicp's test data), whose x has no comb."""
LINE_DISTINCT_X_MIN = 0.5
"""Least share of distinct x values of a line scan. A mover moves while its scanner turns, so
every return has an x of its own (measured 0.90-1.0 on simulated and independent line scans,
0.93 on the real 3D pair); coordinates stored on a grid make a comb of their own (PCL's test
files: 0.003-0.13)."""


_DISTINCT_POINTS = 100_000
"""Points of the sample whose x values are counted for :data:`LINE_DISTINCT_X_MIN`."""


@dataclass(frozen=True)
class LineStructure:
    """How a scan samples x: spacing_m, the typical distance between scan lines; comb_strength,
    how clearly the points fall into lines at all; distinct_x_share, the share of points with
    an x of their own (see :data:`LINE_COMB_MIN`, :data:`LINE_DISTINCT_X_MIN`)."""

    spacing_m: float
    comb_strength: float
    distinct_x_share: float = 1.0

    @property
    def is_line_scan(self) -> bool:
        """The points come from a 2D scanner sweeping the cross-section line by line."""
        return self.comb_strength >= LINE_COMB_MIN and self.distinct_x_share >= LINE_DISTINCT_X_MIN


def estimate_line_spacing(points: NDArray[np.float64]) -> float:
    """Typical distance between scan lines along x (metres): :func:`line_structure`'s."""
    return _comb(_sample(points))[0]


def line_structure(points: NDArray[np.float64]) -> LineStructure:
    """The scan's lines along x, from the points alone.

    A 2D scanner on a mover samples x line by line, so the histogram of x is a comb whose
    tooth spacing is speed / rotation rate: the strongest period between 4 mm and 20 cm of
    the histogram's spectrum. (A line's own spread in x from the mover's motion during the
    rotation blurs the teeth but leaves their period.) The peak's height over the band's median
    tells a line scan from a scan that has no lines (comb_strength 0: too short to tell, taken
    as lines 2 cm apart); a scan whose x values repeat is on a grid, not in lines.
    """
    pts = _sample(points)
    spacing, strength = _comb(pts)
    # A random draw above 600,000 points; below, the first points in firing order (consecutive
    # returns of a moving scanner have x values of their own just the same).
    head = pts[:_DISTINCT_POINTS, 0]
    distinct = len(np.unique(head)) / len(head) if len(head) else 0.0
    return LineStructure(spacing, strength, float(distinct))


def _sample(points: NDArray[np.float64]) -> NDArray[np.float64]:
    pts = np.asarray(points, dtype=np.float64)
    sample = line_spacing_sample(len(pts))
    return pts if sample is None else np.take(pts, sample, axis=0)


def _comb(pts: NDArray[np.float64]) -> tuple[float, float]:
    """(spacing, comb strength) of a sample of points (:func:`line_structure`)."""
    # One 40 degree sector about the cross-section's middle: a line sweeps it in a ninth of a
    # rotation, so its points there share nearly one x even on a 360 degree scanner.
    # Column by column: the same medians, without a strided (N, 2) copy.
    c = np.array([median(pts[:, 1]), median(pts[:, 2])])
    ang = np.degrees(np.arctan2(pts[:, 2] - c[1], pts[:, 1] - c[0]))
    sector = (np.floor((ang + 180.0) / 40.0).astype(np.int64)) % 9
    best = int(np.argmax(np.bincount(sector, minlength=9)))
    x = pts[sector == best, 0]
    bin_m = 0.001
    span = float(x.max() - x.min()) if len(x) else 0.0
    if span < 0.5:
        return 0.02, 0.0
    hist = np.bincount(((x - x.min()) / bin_m).astype(np.int64)).astype(np.float64)
    hist -= gaussian_filter1d(hist, 100.0)  # remove the slow envelope (density, ends)
    power = np.abs(np.fft.rfft(hist)) ** 2
    freqs = np.fft.rfftfreq(len(hist), d=bin_m)
    band = (freqs >= 1 / 0.20) & (freqs <= 1 / 0.004)
    if not band.any():
        return 0.02, 0.0
    in_band = power[band]
    k = int(np.argmax(in_band))
    mid = float(median(in_band))
    strength = float(in_band[k] / mid) if mid > 0 else float("inf")
    return float(1.0 / freqs[band][k]), strength
