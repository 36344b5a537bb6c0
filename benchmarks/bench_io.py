"""Reading speed of tubewatch.io against Open3D's tensor PCD reader, on the same files.

A 1.8M-point PCD (x y z intensity, float32), as one tube segment's scan, is written once as
DATA binary and once as binary_compressed to a temporary folder; each reader reads each file
five times and the median wall time counts.

    .venv/bin/python -m benchmarks.bench_io
"""

from __future__ import annotations

import statistics
import tempfile
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path

import numpy as np

from tubewatch.io import read_point_cloud, write_point_cloud
from tubewatch.scan.types import PointCloud

POINTS = 1_800_000
RUNS = 5


def synthetic_scan(n: int = POINTS, seed: int = 0) -> PointCloud:
    """A tube wall 100 m long and 1.9 m in radius, with intensity: (n, 3) float32 metres."""
    rng = np.random.default_rng(seed)
    chainage = rng.random(n) * 100.0
    angle = rng.random(n) * 2 * np.pi
    radius = 1.9 + rng.normal(scale=0.002, size=n)
    points = np.stack([chainage, radius * np.cos(angle), radius * np.sin(angle)], axis=1)
    intensity = (rng.random(n) * 255).astype(np.float32)
    return PointCloud(points.astype(np.float32), {"intensity": intensity})


def median_seconds(read: Callable[[], object], runs: int = RUNS) -> float:
    times = []
    for _ in range(runs):
        start = time.perf_counter()
        read()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def run() -> dict[str, float]:
    """Median read times and throughputs (million points per second) for both DATA kinds."""
    import open3d as o3d

    cloud = synthetic_scan()
    results: dict[str, float] = {"points": float(len(cloud))}
    with tempfile.TemporaryDirectory() as folder:
        for kind, key in (("binary", "binary"), ("binary_compressed", "compressed")):
            path = Path(folder) / f"scan-{kind}.pcd"
            start = time.perf_counter()
            write_point_cloud(path, cloud, pcd_data=kind)
            results[f"{key}_write_s"] = time.perf_counter() - start
            results[f"{key}_file_mb"] = path.stat().st_size / 1e6
            ours = read_point_cloud(path)
            theirs = o3d.t.io.read_point_cloud(path)
            # Same answer first: a fast wrong reader would be no result.
            if not np.array_equal(ours.points, theirs.point.positions.numpy()):
                raise AssertionError(f"{kind}: tubewatch and Open3D read different points")
            t_ours = median_seconds(partial(read_point_cloud, path))
            t_o3d = median_seconds(partial(o3d.t.io.read_point_cloud, path))
            results[f"{key}_tubewatch_s"] = t_ours
            results[f"{key}_open3d_s"] = t_o3d
            results[f"{key}_tubewatch_mpts_per_s"] = len(cloud) / t_ours / 1e6
            results[f"{key}_open3d_mpts_per_s"] = len(cloud) / t_o3d / 1e6
            results[f"{key}_speed_ratio"] = t_o3d / t_ours  # > 1: tubewatch is faster
    return results


def main() -> None:
    results = run()
    print(f"PCD read, {int(results['points']):,} points (x y z intensity), median of {RUNS} runs")
    for key, label in (("binary", "binary"), ("compressed", "binary_compressed")):
        print(
            f"  {label:<18} {results[f'{key}_file_mb']:6.1f} MB   "
            f"tubewatch {results[f'{key}_tubewatch_mpts_per_s']:6.1f} Mpts/s "
            f"({results[f'{key}_tubewatch_s'] * 1000:6.1f} ms)   "
            f"Open3D {results[f'{key}_open3d_mpts_per_s']:6.1f} Mpts/s "
            f"({results[f'{key}_open3d_s'] * 1000:6.1f} ms)   "
            f"ratio {results[f'{key}_speed_ratio']:.2f}x   "
            f"(write {results[f'{key}_write_s']:.2f} s)"
        )


if __name__ == "__main__":
    main()
