"""Pictures of a comparison: the seed paper's Fig. 15 (reference blue, comparison green, anomalies
red) and the deviation along chainage. Matplotlib is imported only here, only when drawing."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from tubewatch.compare.pipeline import ComparisonResult

BLUE = "#1f4fff"
GREEN = "#19b34a"
RED = "#ff1a1a"


def _thin(points: NDArray[np.floating], n_max: int, seed: int = 0) -> NDArray[np.floating]:
    if len(points) <= n_max:
        return points
    return points[np.random.default_rng(seed).choice(len(points), n_max, replace=False)]


def render_comparison_png(result: ComparisonResult, path: Path, *, n_max: int = 60_000) -> Path:
    """Write a PNG: plan and side views of reference (blue), comparison (green), anomalies (red),
    and |deviation| along chainage with the threshold."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    ref = _thin(result.reference_points, n_max, 1)
    cmp_all = result.aligned_comparison.points
    cmp = _thin(cmp_all, n_max, 2)
    red_cmp = cmp_all[result.comparison_labels >= 0]
    red_ref = result.reference_points[result.reference_labels >= 0]
    red = np.vstack([red_cmp, red_ref]) if len(red_cmp) + len(red_ref) else np.zeros((0, 3))
    x0 = float(result.reference_origin[0])
    fig, axes = plt.subplots(3, 1, figsize=(13, 9), constrained_layout=True)
    for ax, (i, j, name) in zip(
        axes[:2], [(0, 1, "plan view (x, y)"), (0, 2, "side view (x, z)")], strict=True
    ):
        ax.scatter(ref[:, i] + x0, ref[:, j], s=0.2, c=BLUE, label="reference", rasterized=True)
        ax.scatter(cmp[:, i] + x0, cmp[:, j], s=0.2, c=GREEN, label="comparison", rasterized=True)
        if len(red):
            ax.scatter(red[:, i] + x0, red[:, j], s=3, c=RED, label="anomaly", rasterized=True)
        for a in result.anomalies:
            lo, hi = np.asarray(a.bbox_min), np.asarray(a.bbox_max)
            ax.add_patch(
                Rectangle(
                    (lo[i] + x0, lo[j]), hi[i] - lo[i], hi[j] - lo[j], fill=False, ec=RED, lw=1
                )
            )
            ax.annotate(f"#{a.id} {a.kind}", (hi[i] + x0, hi[j]), color=RED, fontsize=7)
        ax.set_title(name)
        ax.set_xlabel("chainage x [m]")
        ax.set_ylabel("y [m]" if j == 1 else "z [m]")
        ax.set_aspect("equal", adjustable="datalim")
    axes[0].legend(loc="upper right", markerscale=15, fontsize=8)
    ax = axes[2]
    dev = np.abs(result.comparison_deviation_m)
    ok = np.isfinite(dev)
    sel = np.flatnonzero(ok)
    if len(sel) > n_max:
        sel = np.random.default_rng(3).choice(sel, n_max, replace=False)
    ax.scatter(cmp_all[sel, 0] + x0, dev[sel] * 1000, s=0.3, c=GREEN, rasterized=True)
    flagged = np.flatnonzero(result.comparison_labels >= 0)
    ax.scatter(cmp_all[flagged, 0] + x0, np.nan_to_num(dev[flagged]) * 1000, s=2, c=RED)
    ax.axhline(result.params.threshold_m * 1000, color="k", ls="--", lw=0.8, label="threshold")
    ax.set_ylim(0, max(100.0, result.params.threshold_m * 3000))
    ax.set_xlabel("chainage x [m]")
    ax.set_ylabel("|deviation| [mm]")
    ax.set_title("point-to-plane deviation of the comparison along the tube")
    ax.legend(loc="upper right", fontsize=8)
    fig.suptitle(
        f"{len(result.anomalies)} anomalies; "
        f"registration RMS {result.registration.rmse_m * 1000:.1f} mm"
    )
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
