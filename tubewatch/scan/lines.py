"""Scan lines: a 2D scanner on a mover samples the tube's axis line by line."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.ndimage import gaussian_filter1d

LINE_SPACING_POINTS = 600_000
"""Points of a scan :func:`estimate_line_spacing` looks at."""


def line_spacing_sample(n: int) -> NDArray[np.int64] | None:
    """The rows of a scan of n points that :func:`estimate_line_spacing` looks at (None: all):
    its estimate of ``points[sample]`` is its estimate of ``points``."""
    if n <= LINE_SPACING_POINTS:
        return None
    return np.random.default_rng(7).integers(0, n, LINE_SPACING_POINTS)


def estimate_line_spacing(points: NDArray[np.float64]) -> float:
    """Typical distance between scan lines along x (metres), from the points alone.

    A 2D scanner on a mover samples x line by line, so the histogram of x is a comb whose
    tooth spacing is speed / rotation rate: the strongest period between 4 mm and 20 cm of
    the histogram's spectrum. (A line's own spread in x from the mover's motion during the
    rotation blurs the teeth but leaves their period.)
    """
    pts = np.asarray(points, dtype=np.float64)
    sample = line_spacing_sample(len(pts))
    if sample is not None:
        pts = np.take(pts, sample, axis=0)
    # One 40 degree sector about the cross-section's middle: a line sweeps it in a ninth of a
    # rotation, so its points there share nearly one x even on a 360 degree scanner.
    # Column by column: the same medians, without a strided (N, 2) copy.
    c = np.array([np.median(pts[:, 1]), np.median(pts[:, 2])])
    ang = np.degrees(np.arctan2(pts[:, 2] - c[1], pts[:, 1] - c[0]))
    sector = (np.floor((ang + 180.0) / 40.0).astype(np.int64)) % 9
    best = int(np.argmax(np.bincount(sector, minlength=9)))
    x = pts[sector == best, 0]
    bin_m = 0.001
    span = float(x.max() - x.min()) if len(x) else 0.0
    if span < 0.5:
        return 0.02
    hist = np.bincount(((x - x.min()) / bin_m).astype(np.int64)).astype(np.float64)
    hist -= gaussian_filter1d(hist, 100.0)  # remove the slow envelope (density, ends)
    power = np.abs(np.fft.rfft(hist)) ** 2
    freqs = np.fft.rfftfreq(len(hist), d=bin_m)
    band = (freqs >= 1 / 0.20) & (freqs <= 1 / 0.004)
    if not band.any():
        return 0.02
    f = freqs[band][int(np.argmax(power[band]))]
    return float(1.0 / f)
