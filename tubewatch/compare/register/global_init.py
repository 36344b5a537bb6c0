"""The seed paper's coarse step, for scans without a prior: FPFH features matched with RANSAC.

Sec. 3.3 and Fig. 8 of the paper; Open3D stays inside the function that uses it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    from tubewatch.compare.register import RegistrationParams


def fpfh_ransac(
    ref: NDArray[np.float64], cmp: NDArray[np.float64], params: RegistrationParams
) -> NDArray[np.float64]:
    """The seed paper's coarse step (Sec. 3.3): FPFH features matched with RANSAC (Open3D)."""
    import open3d as o3d

    v = params.global_fallback_voxel_m
    reg = o3d.pipelines.registration

    def prep(
        points: NDArray[np.float64],
    ) -> tuple[o3d.geometry.PointCloud, o3d.pipelines.registration.Feature]:
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points)).voxel_down_sample(v)
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * v, max_nn=30))
        # open3d's stub makes the optional ``indices`` argument required, hence the ignore.
        feat = reg.compute_fpfh_feature(  # type: ignore[call-arg]
            pc, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * v, max_nn=100)
        )
        return pc, feat

    src, fs = prep(cmp)
    tgt, ft = prep(ref)
    result = reg.registration_ransac_based_on_feature_matching(
        src,
        tgt,
        fs,
        ft,
        True,
        1.5 * v,
        reg.TransformationEstimationPointToPoint(False),
        3,
        [
            reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
            reg.CorrespondenceCheckerBasedOnDistance(1.5 * v),
        ],
        reg.RANSACConvergenceCriteria(100000, 0.999),
    )
    return np.asarray(result.transformation, dtype=np.float64)
