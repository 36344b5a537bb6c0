"""Change detection on its own: a scan against itself and a resampled copy gives nothing; a known
object added, removed or moved gives changed points where it is and nowhere else."""

from __future__ import annotations

import numpy as np
import pytest

from tests.core.sim_cases import box, corridor_pair
from tubewatch.compare.detect import ChangeResult, DetectionParams, detect_changes
from tubewatch.compare.objects import ObjectParams, group_points
from tubewatch.compare.scan_model import ScanModel
from tubewatch.scan.geometry import ScannerGeometry
from tubewatch.simulate import (
    Change,
    MoverParams,
    SceneParams,
    SensorParams,
    SimulationParams,
    simulate_pair,
)

AXIS = ScannerGeometry(axis_yz_m=(0.0, 1.5), source="given")  # the sensor's default mount
PARAMS = DetectionParams()


def models(ref: np.ndarray, cmp: np.ndarray) -> tuple[ScanModel, ScanModel]:
    return (
        ScanModel.build(ref, AXIS, PARAMS.plane_voxel_m),
        ScanModel.build(cmp, AXIS, PARAMS.plane_voxel_m),
    )


def groups(points: np.ndarray, changed: np.ndarray) -> int:
    """Anomaly-sized groups of changed points (what objects would raise)."""
    return group_points(points, changed, ObjectParams()).n_groups


def stray(result: ChangeResult) -> float:
    """Share of points changed in both directions (the LoD is a 95 % level per patch: a few
    noise patches pass it; no object is made of them)."""
    n = len(result.comparison.changed) + len(result.reference.changed)
    return float((result.comparison.changed.sum() + result.reference.changed.sum()) / n)


def error_free_pair(changes: tuple[Change, ...] = (), seed: int = 11):  # noqa: ANN201
    """Two runs of the corridor with exact odometry: the frames agree, so detection alone is
    tested (no registration in between)."""
    return simulate_pair(
        SimulationParams(
            scene=SceneParams(kind="corridor", length_m=6.0),
            sensor=SensorParams(rotation_hz=40.0),
            reference_mover=MoverParams(speed_mps=0.4),
            comparison_mover=MoverParams(speed_mps=0.4),
            changes=changes,
            seed=seed,
        )
    )


def test_a_scan_against_itself_changes_nothing() -> None:
    pts = corridor_pair().reference.points.astype(np.float64)
    ref, cmp = models(pts, pts.copy())
    result = detect_changes(ref, cmp, PARAMS)
    assert not result.comparison.changed.any() and not result.reference.changed.any()
    dev = np.abs(result.comparison.deviation_m)
    assert np.nanmedian(dev) < 0.01 and np.nanquantile(dev, 0.99) < 0.03


def test_a_resampled_run_of_the_same_scene_changes_nothing() -> None:
    # Another run: other line phase, other noise; the frames agree exactly.
    pair = error_free_pair()
    ref, cmp = models(pair.reference.points, pair.comparison.points)
    result = detect_changes(ref, cmp, PARAMS)
    assert stray(result) < 1e-4
    assert groups(cmp.points, result.comparison.changed) == 0
    assert groups(ref.points, result.reference.changed) == 0


@pytest.mark.parametrize("kind", ["add", "remove"])
def test_an_object_added_or_removed_changes_points_only_where_it_is(kind: str) -> None:
    crate = box("crate", (3.0, 0.4, 0.1), (0.2, 0.2, 0.2))
    if kind == "add":
        pair = error_free_pair((Change(kind="add", part=crate),))
    else:
        scene = SceneParams(kind="corridor", length_m=6.0, extra_parts=(crate,))
        pair = simulate_pair(
            SimulationParams(
                scene=scene,
                sensor=SensorParams(rotation_hz=40.0),
                reference_mover=MoverParams(speed_mps=0.4),
                comparison_mover=MoverParams(speed_mps=0.4),
                changes=(Change(kind="remove", target="crate"),),
                seed=11,
            )
        )
    ref, cmp = models(pair.reference.points, pair.comparison.points)
    result = detect_changes(ref, cmp, PARAMS)
    side = result.comparison if kind == "add" else result.reference
    other = result.reference if kind == "add" else result.comparison
    pts = (cmp if kind == "add" else ref).points
    inside = np.all(np.abs(pts - np.array([3.0, 0.4, 0.1])) <= 0.15, axis=1)
    assert side.changed[inside].sum() >= 20
    outside = side.changed & ~inside
    assert outside.sum() < 1e-4 * len(pts) and groups(pts, outside) == 0
    other_pts = (ref if kind == "add" else cmp).points
    assert groups(other_pts, other.changed) == 0
    assert np.median(np.abs(side.deviation_m[side.changed])) > PARAMS.threshold_m


def test_a_larger_along_track_bound_can_only_remove_changes() -> None:
    crate = box("crate", (3.0, 0.4, 0.1), (0.2, 0.2, 0.2))
    pair = error_free_pair((Change(kind="add", part=crate),))
    ref, cmp = models(pair.reference.points, pair.comparison.points)
    tight = detect_changes(ref, cmp, PARAMS)
    loose = detect_changes(ref, cmp, PARAMS, x_bound=lambda p: np.full(len(p), 0.05))
    assert not np.any(loose.comparison.changed & ~tight.comparison.changed)
