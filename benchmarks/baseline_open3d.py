"""The seed paper's method done plainly with Open3D: the baseline TubeWatch is measured against.

Sec. 3.3 of the paper, step by step:

1. voxel-grid downsampling of both models at 5 cm;
2. normals and FPFH features (Eq. 2) of the downsampled models, and RANSAC on feature matches
   for the coarse pose ("fpfh" variant); or the wheel encoder's prior, which for clouds local to
   the same chainage is the identity ("prior" variant);
3. point-to-plane ICP on the downsampled models for the fine pose;
4. at full resolution: reference normals (Open3D's estimate_normals), the nearest reference point d
   of every comparison point s (one batched exact query of Open3D's ``core.nns``; a Python loop of
   KDTreeFlann queries, used before, took 4.2 s against 0.93 s on a 1.87M-point pair), the
   projection distance |n . (s - d)| (Eq. 3, not squared, so it compares with a length), flagged
   above the paper's 20 mm. Variant ``normals="voxel"``: d and n are the nearest 5 cm voxel centroid
   of the reference and its normal instead. Why: at full resolution the 30 nearest neighbours of a
   point lie on its own scan line once lines are a few cm apart, so the "normal" is the line's
   across direction (x), not the surface's; the voxel centroids span several lines;
5. flagged points grouped into objects by DBSCAN; groups of at least 20 points are detections.

Only comparison points are tested (the paper's direction), so every detection has the kind
"changed". Rigid throughout: Open3D's ICP has no along-track scale or shear.

As one process, the way the paper's method would be run on two files (the whole process is what
``benchmarks.bench_scaling`` times against ``tubewatch compare``): ``python -m
benchmarks.baseline_open3d REF CMP [--variant fpfh|prior] [--normals full|voxel] [--threshold M]
[--json OUT]`` reads both files with Open3D, runs :func:`compare_open3d` and writes its result
as JSON (to OUT, else to standard output).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict

from benchmarks.evaluate import SimpleDetection


class BaselineParams(BaseModel):
    """Settings of the plain method; lengths in metres."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    voxel_size_m: float = 0.05
    """The paper's 5 cm."""
    normal_radius_m: float = 0.10
    """Normals of the downsampled models: two voxels."""
    fpfh_radius_m: float = 0.25
    """FPFH support: five voxels (Open3D's tutorial choice)."""
    ransac_distance_m: float = 0.075
    ransac_max_iterations: int = 100_000
    ransac_confidence: float = 0.999
    icp_distance_m: float = 0.10
    icp_max_iterations: int = 50
    normals: Literal["full", "voxel"] = "full"
    """Eq. 3 against full-resolution points and their normals, or against voxel centroids."""
    full_normal_radius_m: float = 0.10
    full_normal_max_nn: int = 30
    threshold_m: float = 0.02
    """The paper's change threshold."""
    dbscan_eps_m: float = 0.05
    dbscan_min_points: int = 10
    min_object_points: int = 20
    seed: int = 0


@dataclass(frozen=True, eq=False)
class BaselineResult:
    """T_reference_comparison (4, 4) maps comparison points into the reference frame."""

    T_reference_comparison: NDArray[np.float64]
    detections: list[SimpleDetection]
    timings_s: dict[str, float]
    fitness: float
    inlier_rmse_m: float
    n_flagged: int
    variant: str
    notes: dict[str, Any] = field(default_factory=dict)


def _cloud(points: NDArray[np.floating]) -> Any:
    import open3d as o3d

    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))


def compare_open3d(
    reference_points: NDArray[np.floating],
    comparison_points: NDArray[np.floating],
    params: BaselineParams = BaselineParams(),
    *,
    variant: str = "fpfh",
    T_init: NDArray[np.float64] | None = None,
) -> BaselineResult:
    """The plain method (module docstring) on reference (N, 3) and comparison (M, 3) points,
    both metres in the same local frame. variant "fpfh" (FPFH + RANSAC, then ICP) or "prior"
    (``T_init``, default identity, then ICP)."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    if variant not in ("fpfh", "prior"):
        raise ValueError(f"variant must be 'fpfh' or 'prior', got {variant!r}")
    timings: dict[str, float] = {}
    t_start = time.perf_counter()

    # 1-2. Downsample, normals, features, coarse pose.
    t = time.perf_counter()
    ref_full, cmp_full = _cloud(reference_points), _cloud(comparison_points)
    ref_ds = ref_full.voxel_down_sample(params.voxel_size_m)
    cmp_ds = cmp_full.voxel_down_sample(params.voxel_size_m)
    normal_search = o3d.geometry.KDTreeSearchParamHybrid(params.normal_radius_m, 30)
    ref_ds.estimate_normals(normal_search)
    cmp_ds.estimate_normals(normal_search)
    timings["downsample_normals"] = time.perf_counter() - t
    T = np.eye(4) if T_init is None else np.asarray(T_init, np.float64)
    notes: dict[str, Any] = {"downsampled": [len(ref_ds.points), len(cmp_ds.points)]}
    if variant == "fpfh":
        t = time.perf_counter()
        feature_search = o3d.geometry.KDTreeSearchParamHybrid(params.fpfh_radius_m, 100)
        ref_f = reg.compute_fpfh_feature(ref_ds, feature_search)
        cmp_f = reg.compute_fpfh_feature(cmp_ds, feature_search)
        timings["fpfh"] = time.perf_counter() - t
        t = time.perf_counter()
        o3d.utility.random.seed(params.seed)
        coarse = reg.registration_ransac_based_on_feature_matching(
            cmp_ds,
            ref_ds,
            cmp_f,
            ref_f,
            True,
            params.ransac_distance_m,
            reg.TransformationEstimationPointToPoint(False),
            3,
            [
                reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
                reg.CorrespondenceCheckerBasedOnDistance(params.ransac_distance_m),
            ],
            reg.RANSACConvergenceCriteria(params.ransac_max_iterations, params.ransac_confidence),
        )
        T = np.asarray(coarse.transformation, np.float64)
        notes["ransac_fitness"] = float(coarse.fitness)
        timings["ransac"] = time.perf_counter() - t

    # 3. Fine pose: point-to-plane ICP on the downsampled models.
    t = time.perf_counter()
    fine = reg.registration_icp(
        cmp_ds,
        ref_ds,
        params.icp_distance_m,
        T,
        reg.TransformationEstimationPointToPlane(),
        reg.ICPConvergenceCriteria(max_iteration=params.icp_max_iterations),
    )
    T = np.asarray(fine.transformation, np.float64)
    timings["icp"] = time.perf_counter() - t

    # 4. Full-resolution point-to-plane distances (Eq. 3).
    t = time.perf_counter()
    if params.normals == "full":
        target = ref_full
        target.estimate_normals(
            o3d.geometry.KDTreeSearchParamHybrid(
                params.full_normal_radius_m, params.full_normal_max_nn
            )
        )
    else:
        target = ref_ds  # normals estimated above
    normals = np.asarray(target.normals)
    ref_xyz = np.asarray(target.points)
    timings["full_normals"] = time.perf_counter() - t
    t = time.perf_counter()
    cmp_full.transform(T)
    cmp_xyz = np.asarray(cmp_full.points)
    nearest = _nearest(ref_xyz, cmp_xyz)
    timings["nearest"] = time.perf_counter() - t
    t = time.perf_counter()
    e = np.abs(np.einsum("ij,ij->i", normals[nearest], cmp_xyz - ref_xyz[nearest]))
    flagged = np.flatnonzero(e > params.threshold_m)
    timings["distances"] = time.perf_counter() - t

    # 5. Objects: DBSCAN on the flagged points.
    t = time.perf_counter()
    detections: list[SimpleDetection] = []
    if len(flagged):
        labels = np.asarray(
            _cloud(cmp_xyz[flagged]).cluster_dbscan(
                params.dbscan_eps_m, params.dbscan_min_points, print_progress=False
            )
        )
        for g in range(int(labels.max(initial=-1)) + 1):
            sel = flagged[labels == g]
            if len(sel) < params.min_object_points:
                continue
            pts = cmp_xyz[sel]
            lo, hi = pts.min(axis=0), pts.max(axis=0)
            detections.append(
                SimpleDetection(
                    "changed",
                    (float(lo[0]), float(lo[1]), float(lo[2])),
                    (float(hi[0]), float(hi[1]), float(hi[2])),
                    n_points=int(len(sel)),
                    extra={"max_deviation_m": float(e[sel].max())},
                )
            )
    timings["clusters"] = time.perf_counter() - t
    timings["total"] = time.perf_counter() - t_start
    return BaselineResult(
        T_reference_comparison=T,
        detections=detections,
        timings_s=timings,
        fitness=float(fine.fitness),
        inlier_rmse_m=float(fine.inlier_rmse),
        n_flagged=int(len(flagged)),
        variant=variant,
        notes=notes,
    )


def _nearest(targets: NDArray[np.float64], queries: NDArray[np.float64]) -> NDArray[np.int64]:
    """Index of each query's nearest target: one batched exact search (open3d.core.nns)."""
    import open3d as o3d

    index = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(targets))
    index.knn_index()
    idx, _ = index.knn_search(o3d.core.Tensor(queries), 1)
    return idx.numpy()[:, 0].astype(np.int64)


def _read_open3d(path: str | Path) -> NDArray[np.float64]:
    """The points (N, 3) of a PCD, PLY or other file Open3D reads, metres as stored."""
    import open3d as o3d

    points = np.asarray(o3d.io.read_point_cloud(Path(path)).points)
    if len(points) == 0:
        raise ValueError(f"{path}: Open3D read no points")
    return points


def main(argv: list[str] | None = None) -> int:
    """The command line of the module docstring; exit 0 done, 3 a file Open3D cannot read."""
    parser = argparse.ArgumentParser(
        description="the paper's method done plainly with Open3D, on two files"
    )
    parser.add_argument("reference")
    parser.add_argument("comparison")
    parser.add_argument("--variant", choices=("fpfh", "prior"), default="fpfh")
    parser.add_argument("--normals", choices=("full", "voxel"), default="full")
    parser.add_argument("--threshold", type=float, default=0.02, help="Eq. 3 threshold, metres")
    parser.add_argument("--json", metavar="OUT", help="write the result here (default: stdout)")
    args = parser.parse_args(argv)
    t = time.perf_counter()
    try:
        reference, comparison = _read_open3d(args.reference), _read_open3d(args.comparison)
    except ValueError as exc:
        print(f"baseline_open3d: {exc}", file=sys.stderr)
        return 3
    read_s = time.perf_counter() - t
    params = BaselineParams(threshold_m=args.threshold, normals=args.normals)
    result = compare_open3d(reference, comparison, params, variant=args.variant)
    document = {
        "variant": result.variant,
        "params": params.model_dump(mode="json"),
        "n_points": [len(reference), len(comparison)],
        "read_s": read_s,
        "timings_s": result.timings_s,
        "T_reference_comparison": result.T_reference_comparison.tolist(),
        "fitness": result.fitness,
        "inlier_rmse_m": result.inlier_rmse_m,
        "n_flagged": result.n_flagged,
        "detections": [asdict(d) for d in result.detections],
        "notes": result.notes,
    }
    text = json.dumps(document, indent=2) + "\n"
    if args.json:
        Path(args.json).write_text(text, encoding="utf-8")
    else:
        sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
