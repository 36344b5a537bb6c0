"""The validation pairs of another simulator (../shared/data/validation), scored as its README
says: a change is found when an anomaly's box comes within 10 cm of the change's box; any other
anomaly is a false one. Each pair is compared with the scanner geometry the pair's truth states
(given) and with none (estimated from the points), through ``tubewatch.compare.pipeline``.

A check that must pass, never the target: the scenes that judge the work are others.

Run: ``python -m benchmarks.bench_validation [--out results.json]``.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.evaluate import core_fingerprint, emit, markdown_table
from tubewatch.compare.pipeline import compare
from tubewatch.io import read_point_cloud
from tubewatch.scan.geometry import ScannerGeometry, SensorSpec

TOL_M = 0.10


def shared_dir() -> Path:
    root = Path(__file__).resolve().parents[1]
    return Path(os.environ.get("TUBEWATCH_SHARED_DIR", root.parent / "shared"))


def _near(a_lo: Any, a_hi: Any, b_lo: Any, b_hi: Any) -> bool:
    return all(a_lo[i] <= b_hi[i] + TOL_M and b_lo[i] - TOL_M <= a_hi[i] for i in range(3))


def score(anomalies: list[Any], truth: dict[str, Any]) -> dict[str, Any]:
    changes = truth["changes"]
    found = [
        any(_near(a.bbox_min, a.bbox_max, c["bbox_min"], c["bbox_max"]) for a in anomalies)
        for c in changes
    ]
    false = [
        a
        for a in anomalies
        if not any(_near(a.bbox_min, a.bbox_max, c["bbox_min"], c["bbox_max"]) for c in changes)
    ]
    return {"found": sum(found), "changes": len(changes), "false": len(false), "per_change": found}


def run(quick: bool = False) -> dict[str, Any]:
    data = shared_dir() / "data" / "validation"
    if not data.is_dir():
        return {"benchmark": "validation", "skipped": f"{data} is absent", "markdown": ""}
    rows, records = [], []
    for case in sorted(p for p in data.iterdir() if p.is_dir()):
        truth = json.loads((case / "truth.json").read_text())
        ref = read_point_cloud(case / "reference.pcd")
        cmp = read_point_cloud(case / "comparison.pcd")
        spec = SensorSpec(axis_yz_m=tuple(truth["scanner"]["axis_yz_m"]))
        for mode in ("given", "estimated"):
            geom = ScannerGeometry.from_spec(spec) if mode == "given" else None
            result = compare(ref, cmp, reference_geometry=geom, comparison_geometry=geom)
            s = score(result.anomalies, truth)
            used = result.reference_geometry
            assert used is not None
            err = float(np.hypot(*np.subtract(used.axis_yz_m, spec.axis_yz_m or (0, 0))))
            records.append(
                {
                    "case": case.name,
                    "geometry": mode,
                    **s,
                    "axis_error_m": err,
                    "timings_s": result.timings_s,
                }
            )
            rows.append(
                [
                    case.name,
                    mode,
                    f"{s['found']} / {s['changes']}",
                    s["false"],
                    f"{1000 * err:.2f}",
                    f"{result.timings_s['total']:.1f}",
                ]
            )
            print(
                f"[validation] {case.name} {mode}: found {s['found']}/{s['changes']}, "
                f"false {s['false']}",
                flush=True,
            )
    ok = all(r["found"] == r["changes"] and r["false"] == 0 for r in records)
    header = ["pair", "geometry", "changes found", "false anomalies", "axis error mm", "compare s"]
    text = "\n".join(
        [
            "## Validation pairs (another simulator)",
            "",
            markdown_table(header, rows),
            "",
            f"All found, none false: {'yes' if ok else 'NO'}.",
            f"(core fingerprint {core_fingerprint()})",
        ]
    )
    return {"benchmark": "validation", "all_ok": ok, "runs": records, "markdown": text}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    emit(run(), args.out)


if __name__ == "__main__":
    main()
