"""A reference run and a comparison run of the same scene, assembled, with the truth between them.

The reference run defines the frame (error-free by default); the comparison run has the scene's
changes applied and, by default, the errors of a real mover (0.2 % encoder scale, 3 cm start
offset, 0.3 degree mount yaw). Both clouds are built with :func:`tubewatch.scan.assemble.assemble`
from the emitted scan lines and odometry, local to the same chainage origin.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, TypedDict

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel

from tubewatch.scan.assemble import AssembleResult, assemble_with_stats
from tubewatch.scan.types import PointCloud, ProgressFn, no_progress
from tubewatch.simulate.mover import MoverParams
from tubewatch.simulate.scenes import Category, Change, Part, SceneParams
from tubewatch.simulate.sensor import SensorParams, SimulatedRun, simulate_run

TRUTH_FORMAT = "tubewatch-simulation-truth/1"

_TRUTH_KIND = {"move": "displaced", "remove": "missing", "add": "appeared"}


class Box(TypedDict):
    """An axis-aligned box, metres: its (x, y, z) minimum and maximum corners."""

    min: list[float]
    max: list[float]


class TruthObject(TypedDict):
    """A part of either run: its box in the reference cloud's frame, the points that hit it."""

    name: str
    category: Category
    shape: str
    aabb_reference_m: Box
    in_reference: bool
    in_comparison: bool
    points_reference: int
    points_comparison: int


class TruthChange(TypedDict):
    """A change made between the runs; ``kind`` is the anomaly kind it should be found as."""

    kind: str
    object: str
    category: Category
    displacement_m: list[float]
    displacement_reference_m: list[float]
    aabb_before_m: Box | None
    aabb_after_m: Box | None
    points_before: int
    points_after: int


class RunTruth(TypedDict):
    """One run's true motion errors, mount and assembly (4x4 matrices as nested lists)."""

    seed: int
    mover: dict[str, Any]
    """:class:`MoverParams` dumped as JSON."""
    encoder_scale_error: float
    start_offset_m: float
    mount_yaw_error_deg: float
    mount_pitch_error_deg: float
    mount_roll_error_deg: float
    T_body_sensor_true: list[list[float]]
    T_body_sensor_nominal: list[list[float]]
    A_cloud_scene: list[list[float]]
    n_lines: int
    assemble_stats: dict[str, Any]
    """:class:`AssembleStats` as a dict."""


class RunsTruth(TypedDict):
    reference: RunTruth
    comparison: RunTruth


class Residual(TypedDict):
    rms: float
    max: float


class PointCounts(TypedDict):
    reference: int
    comparison: int


class SimulationTruth(TypedDict):
    """truth.json (format ``TRUTH_FORMAT``): what a comparison of the pair should find."""

    format: str
    params: dict[str, Any]
    """:class:`SimulationParams` dumped as JSON."""
    frame: str
    chainage_origin_m: float
    scene_chainage_m: float
    objects: list[TruthObject]
    changes: list[TruthChange]
    runs: RunsTruth
    A_reference_comparison_true: list[list[float]]
    T_reference_comparison_true: list[list[float]]
    scale_x_reference_comparison: float
    rigid_residual_m: Residual
    """Of the best rigid fit to the true affine map, over the comparison's points."""
    mapping_exact: bool
    n_points: PointCounts


class SimulationParams(BaseModel, frozen=True):
    """Everything that defines a simulated pair; stored in the truth so it can be reproduced."""

    scene: SceneParams = SceneParams()
    sensor: SensorParams = SensorParams()
    reference_mover: MoverParams = MoverParams()
    comparison_mover: MoverParams = MoverParams(
        encoder_scale_error=0.002, start_offset_m=0.03, mount_yaw_error_deg=0.3
    )
    changes: tuple[Change, ...] = ()
    seed: int = 0
    random_line_phase: bool = True
    """Start each run a random fraction of a line spacing in, as real runs do."""


@dataclass(frozen=True, eq=False)
class SimulatedPair:
    """Reference and comparison clouds, the runs they came from, and the truth (JSON-ready).

    reference_labels / comparison_labels: (N,) int32, the index into the run's ``parts`` of the
    part each point hit.
    """

    params: SimulationParams
    reference: PointCloud
    comparison: PointCloud
    reference_run: SimulatedRun
    comparison_run: SimulatedRun
    reference_labels: NDArray[np.int32]
    comparison_labels: NDArray[np.int32]
    truth: SimulationTruth


@dataclass(frozen=True)
class PairFiles:
    """Where :func:`write_pair` put things."""

    reference: Path
    comparison: Path
    truth: Path


def _scaled(on_progress: ProgressFn, start: float, span: float) -> ProgressFn:
    def scaled(fraction: float, stage: str) -> None:
        on_progress(start + span * fraction, stage)

    return scaled


def _run_seed(seed: int, run: int) -> int:
    return int(np.random.SeedSequence([seed, run]).generate_state(1)[0])


def simulate_pair(params: SimulationParams, on_progress: ProgressFn = no_progress) -> SimulatedPair:
    """Simulate, assemble and describe a reference / comparison pair (see module docstring)."""
    runs: list[SimulatedRun] = []
    for k, (mover, changes) in enumerate(
        ((params.reference_mover, ()), (params.comparison_mover, params.changes))
    ):
        seed = _run_seed(params.seed, k)
        progress = _scaled(on_progress, 0.45 * k, 0.45)
        if params.random_line_phase:
            # Real runs do not start on the same spot: their scan lines fall at different
            # places along x. Without this, two runs sample identical cross-sections.
            spacing = mover.speed_mps / params.sensor.rotation_hz
            jitter = float(np.random.default_rng(seed).uniform(0.0, spacing))
            mover = mover.model_copy(update={"start_m": mover.start_m + jitter})
        runs.append(
            simulate_run(params.scene, params.sensor, mover, seed, progress, changes=changes)
        )
    reference_run, comparison_run = runs
    origin = float(math.floor(reference_run.odometry.chainage_m[0]))
    aparams = params.sensor.assemble_params()
    results: list[AssembleResult] = []
    for k, run in enumerate(runs):
        results.append(
            assemble_with_stats(
                run.lines,
                run.odometry,
                aparams,
                chainage_origin_m=origin,
                on_progress=_scaled(on_progress, 0.9 + 0.04 * k, 0.04),
            )
        )
    labels = [run.point_labels(r.cloud) for run, r in zip(runs, results, strict=True)]
    truth = _truth(params, runs, results, labels, origin)
    on_progress(1.0, "simulate")
    return SimulatedPair(
        params=params,
        reference=results[0].cloud,
        comparison=results[1].cloud,
        reference_run=reference_run,
        comparison_run=comparison_run,
        reference_labels=labels[0],
        comparison_labels=labels[1],
        truth=truth,
    )


def _box(A: NDArray[np.float64], part: Part) -> Box:
    c = part.corners() @ A[:3, :3].T + A[:3, 3]
    return {"min": c.min(axis=0).tolist(), "max": c.max(axis=0).tolist()}


def _rigid_fit(
    P: NDArray[np.float64], Q: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Least-squares rigid T (4, 4) with T P ~ Q (Kabsch) and the residual lengths (N,)."""
    cp, cq = P.mean(axis=0), Q.mean(axis=0)
    U, _, Vt = np.linalg.svd((P - cp).T @ (Q - cq))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, cq - R @ cp
    return T, np.linalg.norm(P @ R.T + T[:3, 3] - Q, axis=1)


def _truth(
    params: SimulationParams,
    runs: list[SimulatedRun],
    results: list[AssembleResult],
    labels: list[NDArray[np.int32]],
    origin: float,
) -> SimulationTruth:
    ref, cmp = runs
    A_ref, A_cmp = (run.affine_scene_to_cloud(origin) for run in runs)
    A_rc = A_ref @ np.linalg.inv(A_cmp)
    # The rigid part: the best rigid fit of the affine map over the comparison cloud's points.
    pts = results[1].cloud.points
    sample = np.random.default_rng(params.seed).choice(len(pts), min(len(pts), 200_000), False)
    P = pts[sample].astype(np.float64)
    T_rc, residual = _rigid_fit(P, P @ A_rc[:3, :3].T + A_rc[:3, 3])

    counts = [
        np.bincount(lb[lb >= 0], minlength=len(run.parts))
        for lb, run in zip(labels, runs, strict=True)
    ]
    ref_index = {p.name: i for i, p in enumerate(ref.parts)}
    cmp_index = {p.name: i for i, p in enumerate(cmp.parts)}
    objects: list[TruthObject] = []
    for name in list(ref_index) + [n for n in cmp_index if n not in ref_index]:
        part = ref.parts[ref_index[name]] if name in ref_index else cmp.parts[cmp_index[name]]
        objects.append(
            {
                "name": name,
                "category": part.category,
                "shape": part.shape,
                "aabb_reference_m": _box(A_ref, part),
                "in_reference": name in ref_index,
                "in_comparison": name in cmp_index,
                "points_reference": int(counts[0][ref_index[name]]) if name in ref_index else 0,
                "points_comparison": int(counts[1][cmp_index[name]]) if name in cmp_index else 0,
            }
        )
    changes: list[TruthChange] = []
    for change in params.changes:
        name = change.name
        before = ref.parts[ref_index[name]] if name in ref_index else None
        after = cmp.parts[cmp_index[name]] if name in cmp_index else None
        d = np.asarray(change.displacement_m, dtype=np.float64)
        category = before.category if before is not None else after.category if after else "object"
        changes.append(
            {
                "kind": _TRUTH_KIND[change.kind],
                "object": name,
                "category": category,
                "displacement_m": d.tolist(),
                "displacement_reference_m": (A_ref[:3, :3] @ d).tolist(),
                "aabb_before_m": _box(A_ref, before) if before is not None else None,
                "aabb_after_m": _box(A_ref, after) if after is not None else None,
                "points_before": int(counts[0][ref_index[name]]) if before is not None else 0,
                "points_after": int(counts[1][cmp_index[name]]) if after is not None else 0,
            }
        )
    exact = all(run.mover.attitude_wobble_deg == 0.0 for run in runs)
    run_truth: RunsTruth = {
        "reference": _run_truth(ref, results[0], A_ref),
        "comparison": _run_truth(cmp, results[1], A_cmp),
    }
    return {
        "format": TRUTH_FORMAT,
        "params": params.model_dump(mode="json"),
        "frame": "reference cloud: tube frame minus (chainage_origin_m, 0, 0); metres",
        "chainage_origin_m": origin,
        "scene_chainage_m": params.scene.chainage_m,
        "objects": objects,
        "changes": changes,
        "runs": run_truth,
        "A_reference_comparison_true": A_rc.tolist(),
        "T_reference_comparison_true": T_rc.tolist(),
        "scale_x_reference_comparison": float(A_rc[0, 0]),
        "rigid_residual_m": {
            "rms": float(np.sqrt(np.mean(residual**2))),
            "max": float(residual.max(initial=0.0)),
        },
        "mapping_exact": exact,
        "n_points": {"reference": len(results[0].cloud), "comparison": len(results[1].cloud)},
    }


def _run_truth(run: SimulatedRun, result: AssembleResult, A: NDArray[np.float64]) -> RunTruth:
    return {
        "seed": run.seed,
        "mover": run.mover.model_dump(mode="json"),
        "encoder_scale_error": run.mover.encoder_scale_error,
        "start_offset_m": run.mover.start_offset_m,
        "mount_yaw_error_deg": run.mover.mount_yaw_error_deg,
        "mount_pitch_error_deg": run.mover.mount_pitch_error_deg,
        "mount_roll_error_deg": run.mover.mount_roll_error_deg,
        "T_body_sensor_true": run.true_poses.T_body_sensor_true.tolist(),
        "T_body_sensor_nominal": run.true_poses.T_body_sensor_nominal.tolist(),
        "A_cloud_scene": A.tolist(),
        "n_lines": len(run.lines),
        "assemble_stats": asdict(result.stats),
    }


def write_pair(
    pair: SimulatedPair, out_dir: Path, write_cloud: Callable[[Path, PointCloud], None]
) -> PairFiles:
    """Write reference.pcd and comparison.pcd with ``write_cloud`` (e.g. the io module's PCD
    writer) and truth.json into out_dir (created if missing)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    files = PairFiles(out_dir / "reference.pcd", out_dir / "comparison.pcd", out_dir / "truth.json")
    write_cloud(files.reference, pair.reference)
    write_cloud(files.comparison, pair.comparison)
    files.truth.write_text(json.dumps(pair.truth, indent=2) + "\n")
    return files
