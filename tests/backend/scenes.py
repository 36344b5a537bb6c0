"""Small synthetic tube scans for the service tests: a ray-cast 2D LiDAR in a round tube.

The scanner sits on the tube axis, at (y, z) = (0, 1.2) m, and sweeps a plane across the tube
every ``line_spacing_m`` along x, as the seed paper's mover does. Each scan says where its
scanner was: the cloud's viewpoint (a PCD file's VIEWPOINT), as the core's assembly writes it,
so no test relies on a default mount. Boxes fixed to the wall give the registration features
along the tube; ``changed=True`` adds an obstacle on the floor, the kind of thing the system
must report.
Occlusion is real: each beam returns the nearest surface only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tubewatch.scan.types import PointCloud

SENSOR_YZ = np.array([0.0, 1.2])
RADIUS_M = 1.2


@dataclass(frozen=True)
class Box:
    lo: tuple[float, float, float]
    hi: tuple[float, float, float]

    @property
    def centre(self) -> np.ndarray:
        return 0.5 * (np.array(self.lo) + np.array(self.hi))


FIXTURES = (
    Box((0.6, 0.85, 1.0), (0.9, 1.3, 1.6)),
    Box((1.9, -1.3, 0.9), (2.3, -0.9, 1.5)),
    Box((3.1, 0.8, 1.6), (3.3, 1.3, 2.1)),
    Box((4.4, -1.3, 0.5), (5.0, -0.95, 1.0)),
)
OBSTACLE = Box((2.6, -0.2, 0.0), (2.9, 0.2, 0.3))
"""In the changed scan: 30 x 40 x 30 cm on the tube floor, centre x = 2.75 m."""


def _hit_box(x: float, d: np.ndarray, box: Box) -> np.ndarray:
    """Ray parameter t (K,) of beams from the sensor along d (K, 2) to the box; inf if none."""
    if not box.lo[0] <= x <= box.hi[0]:
        return np.full(len(d), np.inf)
    lo = np.array(box.lo[1:]) - SENSOR_YZ
    hi = np.array(box.hi[1:]) - SENSOR_YZ
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = lo / d, hi / d
    t_near = np.nanmax(np.minimum(t1, t2), axis=1)
    t_far = np.nanmin(np.maximum(t1, t2), axis=1)
    return np.where((t_far >= t_near) & (t_near > 0), t_near, np.inf)


def tube_scan(
    *,
    length_m: float = 4.0,
    line_spacing_m: float = 0.01,
    beam_step_deg: float = 1.0,
    changed: bool = False,
    offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0),
    noise_m: float = 0.002,
    seed: int = 0,
) -> PointCloud:
    """One scan, points (N, 3) float32; ``offset_m`` shifts the whole scan (mover error), the
    scanner with it; the viewpoint is the scanner's place in the scan's own frame."""
    rng = np.random.default_rng(seed)
    boxes = [*FIXTURES, OBSTACLE] if changed else list(FIXTURES)
    lines = []
    start = rng.uniform(0.0, line_spacing_m)
    for x in np.arange(start, length_m, line_spacing_m):
        angles = np.deg2rad(np.arange(0.0, 360.0, beam_step_deg) + rng.uniform(0, beam_step_deg))
        d = np.column_stack([np.cos(angles), np.sin(angles)])
        # The wall: |sensor + t d - centre| = R with the sensor on the axis, so t = R.
        t = np.full(len(d), RADIUS_M)
        for box in boxes:
            t = np.minimum(t, _hit_box(float(x), d, box))
        t = t + rng.normal(0.0, noise_m, len(t))
        yz = SENSOR_YZ + t[:, None] * d
        lines.append(np.column_stack([np.full(len(t), x), yz]))
    pts = np.concatenate(lines) + np.asarray(offset_m)
    scanner_yz = SENSOR_YZ + np.asarray(offset_m[1:])
    return PointCloud(pts.astype(np.float32), viewpoint=np.array([0.0, *scanner_yz, 1, 0, 0, 0]))
