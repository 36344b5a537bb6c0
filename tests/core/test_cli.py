"""The command line: `tubewatch info`, `simulate` and the `compare --json` contract."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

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
    assert main(["info", str(bad)]) == 3  # bad input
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
            "--las",
            str(tmp_path / "cmp.las"),
            "--ply",
            str(tmp_path / "cmp.ply"),
            "--quiet",
            "--fail-on-anomaly",
        ],
        capture_output=True,
        text=True,
    )
    assert done.stdout == ""  # with --json FILE the summary is not printed unless --verbose
    result = json.loads(out.read_text())
    assert done.returncode == (1 if result["anomalies"] else 0), done.stderr
    _check_export_against_json(tmp_path / "cmp.las", result)
    ply = (tmp_path / "cmp.ply").read_bytes()
    assert b"property float deviation_m\nproperty uchar label" in ply[:600]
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
    assert main(["compare", str(tmp_path / "nope.pcd"), str(tmp_path / "nope2.pcd")]) == 3
    assert "nope.pcd" in capsys.readouterr().err


def test_simulate_refuses_a_bad_change(tmp_path: Path, capsys) -> None:  # noqa: ANN001
    assert main(["simulate", "--change", "move:pillar_10:0.05", "--out", str(tmp_path)]) == 2
    assert "three numbers" in capsys.readouterr().err


def _check_export_against_json(path: Path, result: dict) -> None:
    """The LAS export's extra dimensions say what the JSON result says, point by point."""
    import laspy

    las = laspy.read(path)
    assert str(las.header.version) == "1.4"
    assert {"deviation_m", "label", "anomaly", "source"} <= set(
        las.point_format.extra_dimension_names
    )
    codes = {"appeared": 1, "missing": 2, "displaced": 3, "intrusion": 1}
    anomaly = np.asarray(las.anomaly)
    label = np.asarray(las.label)
    source = np.asarray(las.source)
    deviation = np.asarray(las.deviation_m)
    assert (label[anomaly < 0] == 0).all()
    assert set(np.unique(anomaly[anomaly >= 0])) == {a["id"] for a in result["anomalies"]}
    for a in result["anomalies"]:
        mine = anomaly == a["id"]
        assert (label[mine] == codes[a["kind"]]).all()
        assert int((mine & (source == 2)).sum()) == a["n_points_comparison"]
        assert int((mine & (source == 1)).sum()) == a["n_points_reference"]
        if a["kind"] in ("appeared", "missing"):
            # Its deviation is its points' (a displaced one's is measured between its places).
            peak = np.nanmax(np.abs(deviation[mine]))
            assert peak == pytest.approx(a["max_deviation_m"], abs=1e-4), (a, peak)
    # Coordinates are the reference frame's (origin + local), as in the JSON.
    origin = np.asarray(result["reference_origin"])
    xyz = np.column_stack([las.x, las.y, las.z])
    for a in result["anomalies"]:
        pts = xyz[anomaly == a["id"]] - origin
        assert np.all(pts.min(axis=0) >= np.asarray(a["bbox_min"]) - 0.01)
        assert np.all(pts.max(axis=0) <= np.asarray(a["bbox_max"]) + 0.01)


def test_version_help_and_exit_codes(capsys, tmp_path: Path) -> None:  # noqa: ANN001
    with pytest.raises(SystemExit) as done:
        main(["--version"])
    assert done.value.code == 0 and capsys.readouterr().out.startswith("tubewatch 0.")
    with pytest.raises(SystemExit) as done:
        main(["compare", "--help"])
    text = capsys.readouterr().out
    assert done.value.code == 0
    assert "(default: 0.02)" in text and "exit codes: 0 done, 1 anomalies found" in text
    with pytest.raises(SystemExit) as done:
        main(["compare", "only-one.pcd"])
    assert done.value.code == 2  # usage
    with pytest.raises(SystemExit) as done:
        main(["simulate", "--scene", "sphere", "--out", str(tmp_path)])
    assert done.value.code == 2 and "choose from 'corridor', 'tube'" in capsys.readouterr().err
    assert main(["info", str(tmp_path / "scan.xyzrgb")]) == 3
    assert "--format" in capsys.readouterr().err  # how to name a format the suffix does not


def test_info_json_means_stdout_and_json_out_a_file(shared_data: Path, capsys, tmp_path) -> None:  # noqa: ANN001
    pcd = str(shared_data / "real-pcd" / "bunny.pcd")
    assert main(["info", pcd, "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["points"] == 397
    out = tmp_path / "info.json"
    assert main(["info", pcd, "--json-out", str(out)]) == 0
    assert json.loads(out.read_text())["points"] == 397
    assert "397" in capsys.readouterr().out  # the text summary, as without options


def test_simulate_names_the_parts_and_writes_files_with_the_umask(
    tmp_path: Path,
    capsys,  # noqa: ANN001
) -> None:
    assert main(["simulate", "--change", "move:pillar:0,0.05,0", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "no part 'pillar'" in err and "pillar_10" in err and "bracket_L00" in err
    import os

    old = os.umask(0o022)
    try:
        argv = ["simulate", "--length", "1", "--mover-speed", "1.5", "--quiet", "--json"]
        assert main([*argv, "--out", str(tmp_path / "sim")]) == 0
    finally:
        os.umask(old)
    said = json.loads(capsys.readouterr().out)  # --json: one JSON document on stdout
    for name in ("reference", "comparison"):
        assert (Path(said[name]).stat().st_mode & 0o777) == 0o644


def test_the_progress_bar_shows_elapsed_time_and_eta() -> None:
    import io
    from contextlib import redirect_stderr

    from apps.conventions import progress_bar

    err = io.StringIO()
    with redirect_stderr(err), progress_bar("compare") as on_progress:
        on_progress(0.5, "detect")
    text = err.getvalue().replace("\r", "\n").strip().splitlines()[-1]
    assert "50%" in text and "<" in text and text.endswith(", detect"), text


def test_help_never_shows_a_token_from_the_environment(monkeypatch) -> None:  # noqa: ANN001
    from apps.mover import build_mover_parser

    monkeypatch.setenv("TUBEWATCH_TOKEN", "tw_secret_value")
    text = build_mover_parser().format_help()
    assert "tw_secret_value" not in text
    assert "--length M, --length-m M" in text and "(default: 20.0)" in text
