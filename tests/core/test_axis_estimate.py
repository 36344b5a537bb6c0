"""The scanner's axis from the points alone: firing order, shuffled points, and no scan at all."""

from __future__ import annotations

import numpy as np
import pytest

from tests.core.sim_cases import corridor_pair
from tubewatch.scan.assemble import MountParams
from tubewatch.scan.axis_estimate import FAILED_SIGMA_M, estimate_axis, estimate_geometry
from tubewatch.scan.types import PointCloud
from tubewatch.simulate import (
    MoverParams,
    SceneParams,
    SensorParams,
    SimulationParams,
    simulate_pair,
)


def test_the_axis_of_a_simulated_run_is_found_to_a_millimetre() -> None:
    pair = corridor_pair()
    est = estimate_axis(pair.comparison.points)
    assert est.method == "firing-order"
    assert np.hypot(est.axis_yz_m[0] - 0.0, est.axis_yz_m[1] - 1.5) < 1e-3
    assert est.sigma_m < 2e-3


def test_shuffled_points_are_sorted_by_angle_slice_by_slice() -> None:
    # A scanner off the centreline, low, looking sideways: an unusual mount.
    mount = MountParams(translation_m=(0.0, -0.4, 0.6), rpy_deg=(90.0, 0.0, 0.0))
    pair = simulate_pair(
        SimulationParams(
            scene=SceneParams(kind="corridor", length_m=4.0),
            sensor=SensorParams(rotation_hz=40.0, fov_deg=270.0, mount=mount),
            reference_mover=MoverParams(speed_mps=0.5),
            seed=3,
        )
    )
    pts = pair.reference.points
    shuffled = pts[np.random.default_rng(0).permutation(len(pts))]
    est = estimate_axis(shuffled)
    assert est.method == "slices"
    assert np.hypot(est.axis_yz_m[0] + 0.4, est.axis_yz_m[1] - 0.6) < 2e-3


def test_a_cloud_that_is_no_line_scan_gets_a_wide_uncertainty_not_a_guess() -> None:
    rng = np.random.default_rng(1)
    blob = rng.normal(0.0, 1.0, (20_000, 3)).astype(np.float32)
    geom = estimate_geometry(PointCloud(blob))
    assert geom.source == "estimated"
    assert geom.axis_sigma_m == pytest.approx(FAILED_SIGMA_M)
    assert "could not be estimated" in geom.notes[0]
