"""Bit-identity check of ``compare()`` between two checkouts: a speed-up must not move a value.

Three steps, each run by the checkout's own interpreter (the one whose ``tubewatch`` it imports):

1. ``pairs DIR``: simulate the inputs once and write them to DIR (npz), so both checkouts
   compare the very same clouds: the speed benchmark's corridor pair, the families' tuning
   seeds 3, 11 and 27, and the validation pairs (read from their PCD files at ``save`` time);
2. ``save DIR OUT [NAME ...]``: run ``compare`` on every input or the named ones (the speed
   pair as the speed benchmark runs it, with no geometry given; the others with the scanner
   geometry given and estimated, as their benchmarks do) and pickle every output:
   registration, anomalies, tube profile, per-point arrays, the change result, geometries
   (not the timings);
3. ``diff A B``: compare the cases of save B with save A exactly (``np.array_equal``; NaN
   equals NaN, nothing else is forgiven). Exit status 1 on any difference.

Run as a script, not with ``-m``, so another checkout's interpreter can run this file and still
import its own ``tubewatch``::

    OTHER/.venv/bin/python benchmarks/check_identical.py pairs PAIRS
    OTHER/.venv/bin/python benchmarks/check_identical.py save PAIRS before.pkl
    .venv/bin/python benchmarks/check_identical.py save PAIRS after.pkl
    .venv/bin/python benchmarks/check_identical.py diff before.pkl after.pkl
"""

from __future__ import annotations

import dataclasses
import json
import pickle
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from tubewatch.compare.pipeline import PipelineParams, compare
from tubewatch.io import read_point_cloud, write_point_cloud
from tubewatch.scan.geometry import ScannerGeometry, SensorSpec
from tubewatch.scan.types import PointCloud

FAMILY_SEEDS = (3, 11, 27)
COMPARISON_MOVER = {
    "encoder_scale_error": 0.002,
    "start_offset_m": 0.03,
    "mount_yaw_error_deg": 0.3,
}
"""benchmarks.bench_accuracy.COMPARISON_MOVER, spelled out so this file runs as a script."""
VALIDATION = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "validation"


def make_pairs(out: Path) -> None:
    """Simulate the corridor speed pair and the family pairs into ``out``."""
    from tubewatch.simulate import Change, MoverParams, SimulationParams, simulate_pair
    from tubewatch.simulate.families import random_scenario

    out.mkdir(parents=True, exist_ok=True)
    mover = MoverParams(speed_mps=0.3)
    sim = SimulationParams(
        reference_mover=mover,
        comparison_mover=mover.model_copy(update=COMPARISON_MOVER),
        changes=(Change(kind="move", target="pillar_10", displacement_m=(0.05, 0.0, 0.0)),),
        seed=7,
    )
    cases: dict[str, tuple[Any, dict[str, Any]]] = {"corridor": (simulate_pair(sim), {})}
    for seed in FAMILY_SEEDS:
        scn = random_scenario(seed)
        mount = scn.params.sensor.mount.translation_m
        cases[f"family{seed}"] = (simulate_pair(scn.params), {"axis_yz_m": [mount[1], mount[2]]})
    for name, (pair, meta) in cases.items():
        write_point_cloud(out / f"{name}-ref.npz", pair.reference)
        write_point_cloud(out / f"{name}-cmp.npz", pair.comparison)
        (out / f"{name}.json").write_text(json.dumps(meta))


def _inputs(pairs: Path) -> list[tuple[str, PointCloud, PointCloud, dict[str, Any]]]:
    cases = []
    for meta_path in sorted(pairs.glob("*.json")):
        name = meta_path.stem
        meta = json.loads(meta_path.read_text())
        ref = read_point_cloud(pairs / f"{name}-ref.npz")
        cmp = read_point_cloud(pairs / f"{name}-cmp.npz")
        cases.append((name, ref, cmp, meta))
    for case in sorted(p for p in VALIDATION.iterdir() if p.is_dir()):
        truth = json.loads((case / "truth.json").read_text())
        ref = read_point_cloud(case / "reference.pcd")
        cmp = read_point_cloud(case / "comparison.pcd")
        cases.append((f"validation-{case.name}", ref, cmp, truth["scanner"]))
    return cases


def _without_viewpoint(cloud: PointCloud) -> PointCloud:
    return PointCloud(cloud.points, cloud.fields, cloud.origin, cloud.width, cloud.height)


def flatten(obj: Any, prefix: str = "") -> dict[str, Any]:
    """Every leaf of a result (dataclasses, pydantic models, containers) by its path."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        out: dict[str, Any] = {}
        for f in dataclasses.fields(obj):
            if f.name in {"timings_s", "plane_cache"} or f.name.startswith("_"):
                continue
            out |= flatten(getattr(obj, f.name), f"{prefix}.{f.name}")
        return out
    if hasattr(obj, "model_dump"):
        return {prefix: json.dumps(obj.model_dump(mode="json"), sort_keys=True)}
    if isinstance(obj, dict):
        out = {}
        for k, v in obj.items():
            out |= flatten(v, f"{prefix}[{k!r}]")
        return out
    if isinstance(obj, list | tuple):
        out = {f"{prefix}#len": len(obj)}
        for i, v in enumerate(obj):
            out |= flatten(v, f"{prefix}[{i}]")
        return out
    if isinstance(obj, np.ndarray):
        return {prefix: obj.copy()}
    return {prefix: obj}


def save(pairs: Path, out: Path, only: list[str]) -> None:
    """Run ``compare`` on every input (or those whose name contains one of ``only``), both
    geometry modes; pickle the flattened outputs."""
    results: dict[str, dict[str, Any]] = {}
    for name, ref, cmp, meta in _inputs(pairs):
        if only and not any(o in name for o in only):
            continue
        # The speed benchmark passes no geometry (the file's viewpoint); the others as theirs do.
        modes = ("file",) if "axis_yz_m" not in meta else ("given", "estimated")
        for mode in modes:
            kwargs: dict[str, Any] = {}
            r, c = ref, cmp
            if mode == "given":
                g = ScannerGeometry.from_spec(SensorSpec(axis_yz_m=tuple(meta["axis_yz_m"])))
                kwargs = {"reference_geometry": g, "comparison_geometry": g}
            elif mode == "estimated":
                r, c = _without_viewpoint(ref), _without_viewpoint(cmp)
            t0 = time.perf_counter()
            result = compare(r, c, PipelineParams(), **kwargs)
            key = f"{name}/{mode}"
            results[key] = flatten(result, "result")
            print(
                f"{key}: {len(result.anomalies)} anomalies, total "
                f"{result.timings_s['total']:.2f} s ({time.perf_counter() - t0:.2f} s)",
                flush=True,
            )
    out.write_bytes(pickle.dumps(results))


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        a, b = np.asarray(a), np.asarray(b)
        if a.dtype != b.dtype or a.shape != b.shape:
            return False
        return bool(np.array_equal(a, b, equal_nan=a.dtype.kind in "fc"))
    if isinstance(a, float) and isinstance(b, float) and np.isnan(a) and np.isnan(b):
        return True
    return type(a) is type(b) and bool(a == b)


def diff(a_path: Path, b_path: Path) -> int:
    a, b = pickle.loads(a_path.read_bytes()), pickle.loads(b_path.read_bytes())
    bad = 0
    for case in sorted(set(a) | set(b)):
        if case not in b:
            print(f"{case}: not in the second save (not compared)")
            continue
        if case not in a:
            print(f"{case}: only in the second save")
            bad += 1
            continue
        ra, rb = a[case], b[case]
        keys = sorted(set(ra) | set(rb))
        wrong = [k for k in keys if k not in ra or k not in rb or not _same(ra[k], rb[k])]
        arrays = sum(isinstance(v, np.ndarray) for v in ra.values())
        print(
            f"{case}: {len(keys)} values ({arrays} arrays) compared, "
            f"{'identical' if not wrong else f'{len(wrong)} DIFFER: ' + ', '.join(wrong[:8])}"
        )
        bad += bool(wrong)
    print("ALL IDENTICAL" if bad == 0 else f"{bad} case(s) differ")
    return 1 if bad else 0


def main() -> None:
    cmd, *args = sys.argv[1:]
    if cmd == "pairs":
        make_pairs(Path(args[0]))
    elif cmd == "save":
        save(Path(args[0]), Path(args[1]), args[2:])
    elif cmd == "diff":
        sys.exit(diff(Path(args[0]), Path(args[1])))
    else:
        raise SystemExit(f"unknown command {cmd!r}: pairs, save or diff")


if __name__ == "__main__":
    main()
