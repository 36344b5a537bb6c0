"""Speed: TubeWatch's compare against the paper's method done plainly with Open3D, same data.

Pairs (simulated once, written to a temporary folder, read by every method):

- corridor: the simulator's default, 15 m at 0.3 m/s, 20 Hz, 180 deg (about 1.8 M points per
  scan), pillar_10 moved 5 cm along x, the comparison mover with its usual errors;
- tube: 24 m, 360 deg, 20 Hz, 0.3 m/s (about 6 M points per scan) with the tube scenario's
  changes (benchmarks/bench_accuracy.py).

Each method runs in a fresh subprocess (``--worker``), which reads the pair, runs the method
``repeats`` times and reports its timings and peak memory: the peak RSS (VmHWM, see ``_rss_mb``)
of that process, so it includes the interpreter, the imports and the loaded pair; the value right
after loading is reported too. TubeWatch's time is ``timings_s["total"]`` of
``tubewatch.compare.pipeline.compare``; the baseline's its own total; medians over the repeats.
All are
scored against the truth on the same pair, and on three accuracy cells of bench_accuracy
(unchanged and pillars moved 5 cm along y at 20 Hz, 1.0 m/s; pillar_10 moved 5 cm along x at
40 Hz, 1.0 m/s) so speed is compared with like accuracy.

Run: ``python -m benchmarks.bench_speed [--quick] [--out results.json]``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks import bench_accuracy
from benchmarks.baseline_open3d import BaselineParams, compare_open3d
from benchmarks.evaluate import (
    SimpleDetection,
    category_points,
    core_fingerprint,
    emit,
    fmt,
    mapping_error_m,
    markdown_table,
    score_run,
)
from tubewatch.compare.pipeline import PipelineParams, compare
from tubewatch.io import read_point_cloud, write_point_cloud
from tubewatch.scan.types import PointCloud
from tubewatch.simulate import (
    Change,
    MoverParams,
    SceneParams,
    SensorParams,
    SimulationParams,
    simulate_pair,
)

ROOT = Path(__file__).resolve().parents[1]
METHODS = ("tubewatch", "open3d-fpfh", "open3d-prior", "open3d-prior-voxel")
BASELINES = {
    "open3d-fpfh": ("fpfh", BaselineParams()),
    "open3d-prior": ("prior", BaselineParams()),
    "open3d-prior-voxel": ("prior", BaselineParams(normals="voxel")),
}
"""The paper's method (FPFH + RANSAC + ICP, full-resolution normals); encoder prior + ICP; the
same with Eq. 3 against voxel centroids (see baseline_open3d)."""
GOAL_S = {"corridor": 1.5, "tube": 5.0}
"""Issue 11's goals for ``timings_s["total"]``: the 1.8 M-point corridor, the 6 M-point tube."""
GOAL_RATIO = 20.0


def pair_params(name: str, quick: bool = False) -> SimulationParams:
    """The simulation behind a named speed pair (quick: the corridor at 1.0 m/s)."""
    if name == "corridor":
        mover = MoverParams(speed_mps=1.0 if quick else 0.3)
        return SimulationParams(
            reference_mover=mover,
            comparison_mover=mover.model_copy(update=bench_accuracy.COMPARISON_MOVER),
            changes=(Change(kind="move", target="pillar_10", displacement_m=(0.05, 0.0, 0.0)),),
            seed=7,
        )
    if name == "tube":
        mover = MoverParams(speed_mps=0.3)
        return SimulationParams(
            scene=SceneParams(kind="tube"),
            sensor=SensorParams(fov_deg=360.0),
            reference_mover=mover,
            comparison_mover=mover.model_copy(update=bench_accuracy.COMPARISON_MOVER),
            changes=bench_accuracy.tube_changes(),
            seed=8,
        )
    raise ValueError(f"unknown pair {name!r}")


# --- the worker: one method in a fresh process ----------------------------------------------


def _rss_mb() -> float:
    """Peak resident memory of this process so far, MB.

    VmHWM of /proc/self/status: the process's own high-water mark. Not ru_maxrss, which Linux
    carries across exec, so a worker would report the (large) parent it was forked from.
    """
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # kilobytes on Linux


def _warm_up(method: str, ref: PointCloud, cmp: PointCloud) -> None:
    """One untimed run on the pair's first 2 m, so imports, thread pools and caches are warm
    for every method alike before the timed runs."""

    def head(c: PointCloud) -> PointCloud:
        keep = c.points[:, 0] < c.points[:, 0].min() + 2.0
        return PointCloud(c.points[keep], origin=c.origin, viewpoint=c.viewpoint)

    with contextlib.suppress(Exception):  # a method that cannot run on 2 m is timed cold
        if method == "tubewatch":
            compare(head(ref), head(cmp), PipelineParams())
        else:
            variant, bparams = BASELINES[method]
            compare_open3d(head(ref).points, head(cmp).points, bparams, variant=variant)


def worker(method: str, reference: Path, comparison: Path, repeats: int) -> dict[str, Any]:
    """Read the pair, run ``method`` ``repeats`` times; timings, peak RSS and the last outcome."""
    fingerprint = core_fingerprint()  # the sources this process has just imported
    ref = read_point_cloud(reference)
    cmp = read_point_cloud(comparison)
    rss_loaded = _rss_mb()
    totals, walls, stages = [], [], []
    T = np.eye(4)
    detections: list[dict[str, Any]] = []
    extra: dict[str, Any] = {}
    _warm_up(method, ref, cmp)
    for _ in range(repeats):
        t0 = time.perf_counter()
        if method == "tubewatch":
            result = compare(ref, cmp, PipelineParams())
            wall = time.perf_counter() - t0
            timings = dict(result.timings_s)
            T = result.registration.T_reference_comparison
            extra = {"unconfirmed_changes": result.unconfirmed_changes}
            detections = [
                {"kind": a.kind, "bbox_min": a.bbox_min, "bbox_max": a.bbox_max}
                for a in result.anomalies
            ]
        else:
            variant, bparams = BASELINES[method]
            base = compare_open3d(ref.points, cmp.points, bparams, variant=variant)
            wall = time.perf_counter() - t0
            timings = dict(base.timings_s)
            T = base.T_reference_comparison
            detections = [
                {"kind": d.kind, "bbox_min": d.bbox_min, "bbox_max": d.bbox_max}
                for d in base.detections
            ]
            extra = {"n_flagged": base.n_flagged, **base.notes}
        totals.append(timings["total"])
        walls.append(wall)
        stages.append(timings)
    return {
        "method": method,
        "n_points": [len(ref), len(cmp)],
        "repeats": repeats,
        "total_s": totals,
        "wall_s": walls,
        "stages_s": stages,
        "peak_rss_mb": _rss_mb(),
        "rss_after_load_mb": rss_loaded,
        "T_reference_comparison": np.asarray(T).tolist(),
        "detections": detections,
        "extra": extra,
        "core_fingerprint": fingerprint,
    }


def _run_worker(method: str, files: dict[str, Path], repeats: int, out: Path) -> dict[str, Any]:
    cmd = [
        sys.executable, "-m", "benchmarks.bench_speed", "--worker", method,
        "--reference", str(files["reference"]), "--comparison", str(files["comparison"]),
        "--repeats", str(repeats), "--out", str(out),
    ]  # fmt: skip
    # Run from the checkout so ``benchmarks`` is this package, not another of that name.
    subprocess.run(cmd, cwd=ROOT, check=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
    return json.loads(out.read_text())


# --- the parent: simulate, time every method, score ------------------------------------------


def _score(rec: dict[str, Any], truth: dict[str, Any], length_m: float, pair: Any) -> dict:
    dets = [
        SimpleDetection(d["kind"], tuple(d["bbox_min"]), tuple(d["bbox_max"]))
        for d in rec["detections"]
    ]
    score = score_run(dets, truth, length_m)
    A = np.asarray(truth["A_reference_comparison_true"])
    T = np.asarray(rec["T_reference_comparison"])
    pts = pair.comparison.points
    sample = pts[np.random.default_rng(0).choice(len(pts), min(len(pts), 200_000), False)]
    fixtures = category_points(pts, pair.comparison_labels, pair.comparison_run.parts, "fixture")
    return {
        "recall": score.recall,
        "n_changes": len(score.changes),
        "n_found": score.n_found,
        "false_alarms": len(score.false_alarms),
        "false_alarms_per_100m": score.false_alarms_per_100m,
        "false_alarm_parts": sorted({fa.on_part for fa in score.false_alarms}),
        "registration_error_mm": 1000 * mapping_error_m(T, A, sample),
        "registration_error_fixtures_mm": 1000 * mapping_error_m(T, A, fixtures),
    }


def time_pair(name: str, quick: bool, repeats: dict[str, int]) -> dict[str, Any]:
    """Simulate the named pair, run every method in its own process, score each."""
    sim = pair_params(name, quick)
    print(f"[speed] simulating the {name} pair ...", flush=True)
    pair = simulate_pair(sim)
    records: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="tubewatch-bench-") as tmp:
        files = {
            "reference": Path(tmp) / "reference.npz",
            "comparison": Path(tmp) / "comparison.npz",
        }
        write_point_cloud(files["reference"], pair.reference)
        write_point_cloud(files["comparison"], pair.comparison)
        for method in METHODS:
            n = repeats[method]
            print(f"[speed] {name}: {method}, {n} run(s) ...", flush=True)
            rec = _run_worker(method, files, n, Path(tmp) / f"{method}.json")
            rec["median_s"] = statistics.median(rec["total_s"])
            rec["accuracy"] = _score(rec, pair.truth, sim.scene.length_m, pair)
            rec.pop("detections")
            records[method] = rec
            print(
                f"[speed] {name}: {method} median {rec['median_s']:.2f} s of {rec['total_s']}, "
                f"peak RSS {rec['peak_rss_mb']:.0f} MB, FA {rec['accuracy']['false_alarms']}",
                flush=True,
            )
    tw = records["tubewatch"]["median_s"]
    return {
        "pair": name,
        "n_points": [len(pair.reference), len(pair.comparison)],
        "simulation": sim.model_dump(mode="json"),
        "methods": records,
        "speedup_vs_fpfh": records["open3d-fpfh"]["median_s"] / tw,
        "speedup_vs_prior": records["open3d-prior"]["median_s"] / tw,
        "speedup_vs_fastest_baseline": min(records[m]["median_s"] for m in BASELINES) / tw,
    }


def accuracy_cells(quick: bool) -> list[dict[str, Any]]:
    """TubeWatch and the baselines on accuracy cells (the same cells as in bench_accuracy)."""
    wanted = [
        "corridor unchanged 20 Hz 1 m/s s",
        "corridor y+5cm 20 Hz 1 m/s s",
        "corridor x+5cm pillar_10 40 Hz 1 m/s s",
    ]
    if quick:
        wanted = wanted[:1]
    cells = []
    for prefix in wanted:  # the first seed of each
        cells.append(
            next(c for c in bench_accuracy.corridor_cells(False) if c.name.startswith(prefix))
        )
    out = []
    for cell in cells:
        pair = simulate_pair(cell.params())
        length = cell.params().scene.length_m
        row: dict[str, Any] = {"cell": cell.name}
        res = compare(pair.reference, pair.comparison, PipelineParams())
        row["tubewatch"] = _score(
            {
                "detections": [
                    {"kind": a.kind, "bbox_min": a.bbox_min, "bbox_max": a.bbox_max}
                    for a in res.anomalies
                ],
                "T_reference_comparison": res.registration.T_reference_comparison.tolist(),
            },
            pair.truth,
            length,
            pair,
        )
        for method, (variant, bparams) in BASELINES.items():
            base = compare_open3d(
                pair.reference.points, pair.comparison.points, bparams, variant=variant
            )
            row[method] = _score(
                {
                    "detections": [
                        {"kind": d.kind, "bbox_min": d.bbox_min, "bbox_max": d.bbox_max}
                        for d in base.detections
                    ],
                    "T_reference_comparison": base.T_reference_comparison.tolist(),
                },
                pair.truth,
                length,
                pair,
            )
        print(
            f"[speed] accuracy cell {cell.name}: false alarms "
            + ", ".join(f"{m} {row[m]['false_alarms']}" for m in METHODS),
            flush=True,
        )
        out.append(row)
    return out


def markdown(pairs: list[dict[str, Any]], cells: list[dict[str, Any]]) -> str:
    rows = []
    for p in pairs:
        for method, rec in p["methods"].items():
            acc = rec["accuracy"]
            ratio = f"{rec['median_s'] / p['methods']['tubewatch']['median_s']:.2f}"
            rows.append(
                [
                    p["pair"],
                    f"{p['n_points'][1] / 1e6:.2f}",
                    method,
                    f"{rec['median_s']:.2f} ({rec['repeats']})",
                    ratio,
                    f"{rec['peak_rss_mb']:.0f} ({rec['rss_after_load_mb']:.0f})",
                    f"{acc['n_found']}/{acc['n_changes']}",
                    f"{acc['false_alarms']}",
                    fmt(acc["registration_error_mm"]),
                ]
            )
    header = [
        "pair",
        "points (M)",
        "method",
        "median s (runs)",
        "time / TubeWatch's",
        "peak RSS MB (after load)",
        "found",
        "FA",
        "reg err mm",
    ]
    lines = [
        "## Speed: TubeWatch against the paper's method in Open3D (same data, same run)",
        "",
        markdown_table(header, rows),
        "",
    ]
    for p in pairs:
        tw = p["methods"]["tubewatch"]["median_s"]
        goal = GOAL_S.get(p["pair"], GOAL_S["corridor"])
        lines.append(
            f"- {p['pair']}: TubeWatch {tw:.2f} s (goal <= {goal:g} s: "
            f"{'met' if tw <= goal else 'NOT met'}); speed-up over FPFH+RANSAC+ICP "
            f"{p['speedup_vs_fpfh']:.1f}x (goal >= {GOAL_RATIO:g}x: "
            f"{'met' if p['speedup_vs_fpfh'] >= GOAL_RATIO else 'NOT met'}), over prior+ICP "
            f"{p['speedup_vs_prior']:.1f}x, over the fastest baseline "
            f"{p['speedup_vs_fastest_baseline']:.1f}x (below 1: the baseline is faster)."
        )
        for method, rec in p["methods"].items():
            st = rec["stages_s"][-1]
            lines.append(
                f"  - {method} stages (last run): "
                + ", ".join(f"{k} {v:.2f}" for k, v in st.items() if k != "total")
            )
    lines += [
        "",
        "Peak RSS: VmHWM of a fresh subprocess per method (interpreter, imports and the "
        "loaded pair included; in brackets the value right after loading). Load average at "
        f"the start: {pairs[0].get('loadavg', '-') if pairs else '-'}. Core fingerprint of the "
        "TubeWatch workers: "
        + ", ".join(sorted({p["methods"]["tubewatch"].get("core_fingerprint", "-") for p in pairs}))
        + ".",
        "",
    ]
    if cells:
        header2 = ["cell", "method", "found", "FA", "FA/100 m", "reg err mm", "FA on"]
        rows2 = []
        for c in cells:
            for method in METHODS:
                a = c[method]
                rows2.append(
                    [
                        c["cell"],
                        method,
                        f"{a['n_found']}/{a['n_changes']}",
                        a["false_alarms"],
                        fmt(a["false_alarms_per_100m"]),
                        fmt(a["registration_error_mm"]),
                        ", ".join(a["false_alarm_parts"][:6])
                        + (" ..." if len(a["false_alarm_parts"]) > 6 else ""),
                    ]
                )
        lines += ["### Like with like: accuracy cells", "", markdown_table(header2, rows2)]
    return "\n".join(lines)


def run(quick: bool = False) -> dict[str, Any]:
    """Time both pairs (quick: the corridor at 1.0 m/s, one run each) and score the methods."""
    t0 = time.perf_counter()
    load = [round(v, 2) for v in os.getloadavg()]
    if quick:
        reps = dict.fromkeys(METHODS, 1)
        pairs = [time_pair("corridor", True, reps)]
    else:
        pairs = [
            time_pair("corridor", False, dict.fromkeys(METHODS, 3)),
            time_pair("tube", False, dict.fromkeys(METHODS, 2)),
        ]
    for p in pairs:
        p["loadavg"] = load
    cells = accuracy_cells(quick)
    return {
        "benchmark": "speed",
        "quick": quick,
        "wall_s": time.perf_counter() - t0,
        "loadavg_start": load,
        "cpu_count": os.cpu_count(),
        "pairs": pairs,
        "accuracy_cells": cells,
        "markdown": markdown(pairs, cells),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a small pair, one run each")
    parser.add_argument("--out", type=Path, help="write the JSON results here")
    parser.add_argument("--worker", choices=METHODS, help=argparse.SUPPRESS)
    parser.add_argument("--reference", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--comparison", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--repeats", type=int, default=3, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        result = worker(args.worker, args.reference, args.comparison, args.repeats)
        if args.out:
            args.out.write_text(json.dumps(result) + "\n")
        return
    emit(run(quick=args.quick), args.out)


if __name__ == "__main__":
    main()
