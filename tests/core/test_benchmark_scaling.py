"""The scaling benchmark's pieces: the power-law fit, the sizes it simulates, and the Open3D
baseline's command line it times against ``tubewatch compare``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from benchmarks import baseline_open3d
from benchmarks.bench_scaling import Case, fit_power, sweeps
from tubewatch.io import write_point_cloud
from tubewatch.scan.types import PointCloud
from tubewatch.simulate import simulate_pair


def test_fit_recovers_a_known_power_law() -> None:
    x = np.array([0.5e6, 1e6, 2e6, 4e6, 8e6])
    fit = fit_power(x, 3e-6 * x**1.25)
    assert fit.b == pytest.approx(1.25, abs=1e-9)
    assert fit.a == pytest.approx(3e-6, rel=1e-6)
    assert fit.r2 == pytest.approx(1.0)
    assert fit.local == pytest.approx((1.25,) * 4)


def test_fit_reports_where_the_slope_bends() -> None:
    # Flat (fixed cost) below 2 M points, linear above: the overall b lies between, the local
    # slopes show the bend.
    x = np.array([0.5e6, 1e6, 2e6, 4e6, 8e6])
    fit = fit_power(x, np.maximum(x, 2e6))
    assert fit.local == pytest.approx((0.0, 0.0, 1.0, 1.0))
    assert 0.0 < fit.b < 1.0
    assert fit.r2 < 1.0


def test_sweeps_share_the_one_case_they_have_in_common() -> None:
    plan = sweeps(quick=False)
    assert {c.key for c in plan["points"]} & {c.key for c in plan["length"]} == {"15m-40kHz-0.3mps"}
    for cases in plan.values():
        sizes = [c.expected_mpoints for c in cases]
        assert sizes == sorted(sizes) and sizes[0] <= 1.0 and sizes[-1] > 7.0
    assert "speed" not in sweeps(quick=True)


def test_expected_points_match_the_simulated_pair() -> None:
    case = Case(length_m=2.0, pulse_rate_hz=20_000.0, speed_mps=0.3, repeats=1)
    pair = simulate_pair(case.params())
    assert pair.params.sensor.pulse_rate_hz == 20_000.0
    assert pair.params.comparison_mover.encoder_scale_error != 0.0  # the usual mover errors
    assert len(pair.reference) == pytest.approx(case.expected_mpoints * 1e6, rel=0.03)
    assert [c["object"] for c in pair.truth["changes"]] == ["pillar_10"]


def test_baseline_command_line_writes_its_result(tmp_path: Path) -> None:
    pair = simulate_pair(Case(2.0, 20_000.0, 0.3, 1).params())
    ref, cmp, out = tmp_path / "ref.pcd", tmp_path / "cmp.pcd", tmp_path / "out.json"
    write_point_cloud(ref, pair.reference)
    write_point_cloud(cmp, pair.comparison)
    code = baseline_open3d.main([str(ref), str(cmp), "--variant", "prior", "--json", str(out)])
    assert code == 0
    doc = json.loads(out.read_text())
    assert doc["variant"] == "prior"
    assert doc["n_points"] == [len(pair.reference), len(pair.comparison)]
    assert np.asarray(doc["T_reference_comparison"]).shape == (4, 4)
    assert doc["timings_s"]["total"] > 0.0
    for d in doc["detections"]:
        assert d["kind"] == "changed" and len(d["bbox_min"]) == len(d["bbox_max"]) == 3


def test_baseline_command_line_refuses_a_file_without_points(tmp_path: Path) -> None:
    empty = tmp_path / "empty.pcd"
    write_point_cloud(empty, PointCloud(np.zeros((0, 3), np.float32)))
    assert baseline_open3d.main([str(empty), str(empty), "--json", str(tmp_path / "o")]) == 3
    assert not (tmp_path / "o").exists()
