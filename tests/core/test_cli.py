"""The command line: `tubewatch info`, `simulate` and the `compare --json` contract."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from apps.cli import main


def test_info_prints_the_json_contract(shared_data: Path, capsys) -> None:  # noqa: ANN001
    assert main(["info", str(shared_data / "real-pcd" / "office1.pcd"), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) == {"points", "finite_points", "fields", "bbox_min", "bbox_max"}
    assert out["points"] == 307200 and out["finite_points"] == 254456
    assert out["fields"][:3] == ["x", "y", "z"] and "rgb" in out["fields"]


def test_info_on_a_broken_file_names_the_problem(tmp_path: Path, capsys) -> None:  # noqa: ANN001
    bad = tmp_path / "bad.pcd"
    bad.write_bytes(b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4\n")
    assert main(["info", str(bad)]) == 2
    assert "bad.pcd" in capsys.readouterr().err


def test_simulate_then_compare_writes_the_contract(tmp_path: Path) -> None:
    """The installed entry point, end to end: simulate a moved pillar, compare, read the JSON."""
    exe = [sys.executable, "-m", "apps.cli"]
    sim = tmp_path / "sim"
    subprocess.run(
        [
            *exe,
            "simulate",
            "--scene",
            "corridor",
            "--length",
            "6",
            "--speed",
            "0.6",
            "--quiet",
            "--change",
            "move:pillar_10:0,0.05,0",
            "--out",
            str(sim),
        ],
        check=True,
        capture_output=True,
        text=True,
    )
    assert {p.name for p in sim.iterdir()} == {"reference.pcd", "comparison.pcd", "truth.json"}
    truth = json.loads((sim / "truth.json").read_text())
    out = tmp_path / "result.json"
    done = subprocess.run(
        [
            *exe,
            "compare",
            str(sim / "reference.pcd"),
            str(sim / "comparison.pcd"),
            "--threshold",
            "0.02",
            "--json",
            str(out),
            "--png",
            str(tmp_path / "fig.png"),
            "--quiet",
        ],
        check=True,
        capture_output=True,
        text=True,
    )
    assert done.stdout == ""  # with --json the summary is not printed unless --verbose
    result = json.loads(out.read_text())
    reg = result["registration"]
    assert np.asarray(reg["T_reference_comparison"]).shape == (4, 4)
    assert isinstance(reg["rmse_m"], float) and isinstance(reg["converged"], bool)
    keys = {
        "id",
        "kind",
        "centroid",
        "bbox_min",
        "bbox_max",
        "chainage_m",
        "max_deviation_m",
        "n_points",
        "severity",
    }
    assert len(result["anomalies"]) == 1
    a = result["anomalies"][0]
    assert keys <= set(a) and a["kind"] == "displaced"
    before = truth["changes"][0]["aabb_before_m"]
    assert before["min"][0] - 0.05 <= a["centroid"][0] <= before["max"][0] + 0.05
    assert "summary" in result["tube"] and "total" in result["timings_s"]
    assert (tmp_path / "fig.png").stat().st_size > 10_000


def test_compare_refuses_a_missing_file(tmp_path: Path, capsys) -> None:  # noqa: ANN001
    assert main(["compare", str(tmp_path / "nope.pcd"), str(tmp_path / "nope2.pcd")]) == 2
    assert "nope.pcd" in capsys.readouterr().err


def test_simulate_refuses_a_bad_change(tmp_path: Path, capsys) -> None:  # noqa: ANN001
    assert main(["simulate", "--change", "move:pillar_10:0.05", "--out", str(tmp_path)]) == 2
    assert "three numbers" in capsys.readouterr().err
