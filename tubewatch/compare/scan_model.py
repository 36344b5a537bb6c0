"""One scan as the comparison's stages see it, built once and shared (py4dgeo's Epoch).

Registration needs the reference's plane map; detection needs both scans' plane maps, range
images about their own axes, noise and line spacing; objects need the line spacing. Each is
computed once per scan here instead of in every stage (the range image on request: one
detection direction reads it).
"""

from __future__ import annotations

from concurrent.futures import Executor, Future
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from tubewatch.compare.free_space import FreeSpaceParams, RangeImage, bin_x_for, build_range_image
from tubewatch.compare.voxel import Planes, VoxelMap, build_voxel_map, fit_planes
from tubewatch.scan.geometry import ScannerGeometry
from tubewatch.scan.lines import LineStructure, line_structure
from tubewatch.scan.median import median
from tubewatch.scan.types import run_beside


@dataclass(frozen=True, eq=False)
class ScanModel:
    """points: (N, 3) float64, metres, in the comparison's frame (the reference's local frame);
    geometry: the scanner's axis in that frame; planes: the plane map (voxels of
    ``plane_voxel_m`` with covariances); noise_sigma_m: the sensor's noise along surface
    normals; lines: how the scan samples x (the distance between its lines).

    A plane map built here keeps no ``point_voxel``: no stage reads it, and it is (N,) int64
    (48 MB a 6 M-point scan, held from registration to the end of detection)."""

    points: NDArray[np.float64]
    geometry: ScannerGeometry
    planes: VoxelMap
    noise: Future[float]
    """The noise, found beside the stages that do not read it (:attr:`noise_sigma_m`)."""
    lines: LineStructure

    @classmethod
    def build(
        cls,
        points: NDArray[np.floating],
        geometry: ScannerGeometry,
        plane_voxel_m: float,
        *,
        planes: VoxelMap | None = None,
        side: Executor | None = None,
    ) -> ScanModel:
        """The model of a scan's points (N, 3), metres. ``side``: a second thread, on which
        the line structure is found while the plane map is built here, and the noise (a plane
        fit of the whole map) while the caller goes on; each the same values as found here."""
        pts = np.asarray(points, dtype=np.float64)
        lines_later = run_beside(side, line_structure, pts)
        vmap = (
            planes
            if planes is not None
            else replace(
                build_voxel_map(pts, plane_voxel_m, with_covariance=True),
                point_voxel=np.zeros(0, np.intp),
            )
        )
        lines = lines_later.result()
        noise = run_beside(side, noise_sigma, vmap, lines.is_line_scan)
        return cls(pts, geometry, vmap, noise, lines)

    @property
    def noise_sigma_m(self) -> float:
        """The sensor's noise along surface normals (metres): :func:`noise_sigma` of the
        plane map."""
        return self.noise.result()

    @property
    def axis_yz_m(self) -> tuple[float, float]:
        return self.geometry.axis_yz_m

    @property
    def line_spacing_m(self) -> float:
        """The distance between scan lines along x (metres)."""
        return self.lines.spacing_m

    def fitted_planes(self, min_points: int = 4) -> Planes:
        """The plane map's planes (fitted once), as this scan's sampling allows."""
        return fit_planes(self.planes, min_points, line_scan=self.lines.is_line_scan)

    def range_image(self, x0_m: float, x1_m: float, params: FreeSpaceParams) -> RangeImage:
        """The scan's range image about its axis over [x0_m, x1_m), built on each call: the
        one detection direction that reads it needs it once, and kept, the two scans' images
        of a 6 M-point pair held 0.23 GB to the end of the comparison."""
        bin_x = bin_x_for(self.line_spacing_m, params)
        return build_range_image(self.points, self.axis_yz_m, params, x0_m, x1_m, bin_x)


def noise_sigma(vmap: VoxelMap, line_scan: bool = False) -> float:
    """Robust sensor noise: the median spread of well-filled voxels along their normal
    (line_scan: see :func:`~tubewatch.compare.voxel.fit_planes`)."""
    planes = fit_planes(vmap, min_points=4, line_scan=line_scan)
    sel = planes.well_defined & (vmap.counts >= 10)
    if not sel.any():
        return 0.01
    return float(median(planes.sigma_m[sel]))
