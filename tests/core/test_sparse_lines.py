"""Scans whose lines lie far apart (a fast mover, a slow rotation): the line structure is read
from the points, a neighbourhood holding one line is not taken for a plane facing along x, and
a change is found between the other scan's sparse lines only where it spans them."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tests.core.sim_cases import box
from tubewatch.compare.detect import DetectionParams, line_gap
from tubewatch.compare.pipeline import PipelineParams, compare
from tubewatch.compare.scan_model import ScanModel
from tubewatch.compare.voxel import build_voxel_map, fit_planes
from tubewatch.io import read_point_cloud
from tubewatch.scan.geometry import ScannerGeometry
from tubewatch.scan.lines import line_structure
from tubewatch.simulate import (
    Change,
    MoverParams,
    SceneParams,
    SensorParams,
    SimulationParams,
    simulate_pair,
)

AXIS = ScannerGeometry(axis_yz_m=(0.0, 0.0), source="given")  # at the round wall's centre


def arc_lines(spacing_m: float, n_lines: int, seed: int = 0) -> np.ndarray:
    """Cross-section lines of a round wall (radius 1.5 m, 10 mm range noise), ``spacing_m``
    apart along x."""
    rng = np.random.default_rng(seed)
    theta = rng.uniform(0.0, 2 * np.pi, (n_lines, 3000))
    x = np.arange(n_lines)[:, None] * spacing_m + rng.normal(0, 0.001, theta.shape)
    r = 1.5 + rng.normal(0, 0.01, theta.shape)
    return np.stack([x, r * np.cos(theta), r * np.sin(theta)], axis=-1).reshape(-1, 3)


def test_lines_are_told_from_a_scan_without_lines() -> None:
    for spacing, n_lines in ((0.05, 60), (0.13, 40), (0.18, 12)):
        lines = line_structure(arc_lines(spacing, n_lines))
        assert lines.is_line_scan
        assert lines.spacing_m == pytest.approx(spacing, rel=0.05)
    rng = np.random.default_rng(3)
    cloud = rng.uniform([0, -2, -2], [3, 2, 2], (200_000, 3))  # points anywhere along x
    assert not line_structure(cloud).is_line_scan
    on_grid = np.round(arc_lines(0.05, 60) / 0.005) * 0.005  # stored at 5 mm: a comb too
    assert not line_structure(on_grid).is_line_scan


@pytest.mark.parametrize(
    "name",
    [
        "real-registration/source.ply",  # a 3D LiDAR outdoors
        "real-registration/target.ply",
        "real-pcd/car6.pcd",  # coordinates on a grid: combs along every axis
        "real-pcd/cturtle.pcd",
        "real-pcd/office1.pcd",
    ],
)
def test_real_scans_that_are_not_line_scans_are_not_taken_for_them(
    shared_data: Path, name: str
) -> None:
    points = read_point_cloud(shared_data / name).finite().points.astype(np.float64)
    for axes in ((0, 1, 2), (1, 0, 2), (2, 1, 0)):  # whichever axis is taken for the tube's
        assert not line_structure(points[:, axes]).is_line_scan


def test_the_independent_simulators_scans_are_line_scans(shared_data: Path) -> None:
    for pair in ("corridor_changed", "tube_changed"):
        for name in ("reference.pcd", "comparison.pcd"):
            cloud = read_point_cloud(shared_data / "validation" / pair / name)
            lines = line_structure(cloud.finite().points.astype(np.float64))
            assert lines.is_line_scan, (pair, name, lines)


def test_one_line_of_a_round_wall_is_not_a_plane_facing_along_x() -> None:
    pts = arc_lines(0.18, 12)  # lines farther apart than a pooled neighbourhood (15 cm)
    vmap = build_voxel_map(pts, 0.05, with_covariance=True)
    as_any = fit_planes(vmap, min_points=4)
    as_lines = fit_planes(vmap, min_points=4, line_scan=True)
    full = as_any.well_defined & (vmap.counts >= 10)
    # Fitted blindly, a noisy line is no thin line: its plane faces x and reads the line's
    # thinness (1 mm) as the noise.
    assert np.mean(np.abs(as_any.normals[full, 0]) > 0.9) > 0.5
    assert np.median(as_any.sigma_m[full]) < 0.003
    # Known to be lines: every normal lies in the cross-section, the noise is the wall's 10 mm.
    assert np.abs(as_lines.normals[full, 0]).max() < 0.9
    assert np.median(as_lines.sigma_m[full]) == pytest.approx(0.01, rel=0.2)
    model = ScanModel.build(pts, AXIS, 0.05)
    assert model.lines.is_line_scan
    assert model.noise_sigma_m == pytest.approx(0.01, rel=0.2)


def test_sparse_lines_widen_the_free_space_gap_and_ask_for_their_span() -> None:
    fs = DetectionParams().free_space
    sparse = ScanModel.build(arc_lines(0.13, 40), AXIS, 0.05)
    test, min_extent = line_gap(sparse, fs)
    assert test.max_line_gap_m == pytest.approx(fs.gap_line_spacings * sparse.line_spacing_m)
    assert min_extent == pytest.approx(0.9 * sparse.line_spacing_m)
    dense = ScanModel.build(arc_lines(0.03, 100), AXIS, 0.05)
    assert line_gap(dense, fs) == (fs, 0.0)


def sparse_pair(changes: tuple[Change, ...], seed: int):  # noqa: ANN201
    """A corridor scanned at 15 Hz and 2 m/s: lines about 13 cm apart in both runs."""
    mover = MoverParams(speed_mps=2.0)
    return simulate_pair(
        SimulationParams(
            scene=SceneParams(kind="corridor", length_m=12.0),
            sensor=SensorParams(rotation_hz=15.0),
            reference_mover=mover,
            comparison_mover=mover.model_copy(
                update={"encoder_scale_error": -0.002, "start_offset_m": 0.02}
            ),
            changes=changes,
            seed=seed,
        )
    )


def run(pair) -> list:  # noqa: ANN001
    mount = pair.params.sensor.mount.translation_m  # the simulated scanner's own place
    geometry = ScannerGeometry(axis_yz_m=(mount[1], mount[2]), source="given")
    result = compare(
        pair.reference,
        pair.comparison,
        PipelineParams(),
        reference_geometry=geometry,
        comparison_geometry=geometry,
    )
    return result.anomalies


@pytest.mark.parametrize(
    "seed", [int(s) for s in np.random.default_rng(2026).integers(0, 10_000, 2)]
)
def test_an_unchanged_sparse_pair_has_no_anomaly(seed: int) -> None:
    assert run(sparse_pair((), seed)) == []


@pytest.mark.parametrize(
    "seed", [int(s) for s in np.random.default_rng(1212).integers(0, 10_000, 2)]
)
def test_a_new_object_spanning_several_sparse_lines_is_found_where_it_is(seed: int) -> None:
    crate = box("crate", (6.0, 0.4, 0.15), (0.45, 0.3, 0.3))  # 45 cm along x: 3 lines or more
    anomalies = run(sparse_pair((Change(kind="add", part=crate),), seed))
    assert [a.kind for a in anomalies] == ["appeared"]
    (a,) = anomalies
    assert a.centroid[0] == pytest.approx(6.0, abs=0.25)
    assert a.centroid[1] == pytest.approx(0.4, abs=0.15)
