"""``make bench``: run every benchmark module and write results.json and report.md.

Each module ``benchmarks/bench_*.py`` has ``run(quick: bool = False) -> dict``. A module that is
missing or fails is reported in both outputs and the others still run. A module's ``markdown``
entry goes into the report as it is; other modules get a table of their top-level figures.

Run: ``python -m benchmarks.run [--quick] [--only accuracy speed] [--out benchmarks/out]``.
"""

from __future__ import annotations

import argparse
import importlib
import inspect
import json
import os
import platform
import sys
import time
import traceback
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from benchmarks.evaluate import core_fingerprint, markdown_table

MODULES = (
    "simulate",
    "io",
    "real",
    "validation",
    "accuracy",
    "families",
    "speed",
    "scaling",
    "service",
    "stream",
    "alarms",
)
"""Cheap ones first, so a failure late in a long run still leaves their results."""
OUT_DIR = Path(__file__).resolve().parent / "out"


def run_module(name: str, quick: bool) -> dict[str, Any]:
    """Import benchmarks.bench_<name> and call its run(); errors become a record."""
    t0 = time.perf_counter()
    try:
        module = importlib.import_module(f"benchmarks.bench_{name}")
    except ModuleNotFoundError as exc:
        if exc.name == f"benchmarks.bench_{name}":
            return {"status": "missing", "error": f"benchmarks/bench_{name}.py does not exist"}
        return _failure(exc, t0, "import")
    except Exception as exc:  # a module that cannot even be imported is reported, not fatal
        return _failure(exc, t0, "import")
    try:
        accepts_quick = "quick" in inspect.signature(module.run).parameters
        result = module.run(quick=quick) if accepts_quick else module.run()
    except Exception as exc:  # one broken benchmark must not lose the others' results
        return _failure(exc, t0, "run")
    if not accepts_quick and quick:
        result = {**result, "note": "run() has no quick mode; ran in full"}
    return {"status": "ok", "wall_s": time.perf_counter() - t0, "result": result}


def _failure(exc: Exception, t0: float, stage: str) -> dict[str, Any]:
    return {
        "status": "failed",
        "error": f"{stage}: {type(exc).__name__}: {exc}",
        "traceback": traceback.format_exc(),
        "wall_s": time.perf_counter() - t0,
    }


def _write(out: Path, records: dict[str, dict[str, Any]], meta: dict[str, Any]) -> str:
    """Write results.json and report.md (after every module, so a crash keeps what ran)."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(
        json.dumps({"meta": meta, "benchmarks": records}, indent=2, default=float) + "\n"
    )
    text = report(records, meta)
    (out / "report.md").write_text(text + "\n")
    return text


def _generic_markdown(name: str, result: dict[str, Any]) -> str:
    rows = [
        [k, v if not isinstance(v, float) else f"{v:.4g}"]
        for k, v in result.items()
        if isinstance(v, str | int | float | bool) or v is None
    ]
    return f"## {name}\n\n" + markdown_table(["figure", "value"], rows)


def report(records: dict[str, dict[str, Any]], meta: dict[str, Any]) -> str:
    lines = [
        "# TubeWatch benchmarks",
        "",
        f"Run {meta['started']} ({'quick' if meta['quick'] else 'full'}), Python "
        f"{meta['python']}, {meta['cpu_count']} CPUs, load average at the start "
        f"{meta['loadavg_start']}, {meta['wall_s']:.0f} s in all. Timings are medians where "
        "repeated; ratios are against the baseline timed on the same data in the same run. "
        f"Core sources: fingerprint {meta['core_fingerprint_start']} at the start, "
        f"{meta['core_fingerprint_end']} at the end"
        + (
            "."
            if meta["core_fingerprint_start"] == meta["core_fingerprint_end"]
            else " (**the core changed during the run**: modules imported later, e.g. the speed "
            "benchmark's worker processes, ran the newer code)."
        ),
        "",
    ]
    problems = [(n, r) for n, r in records.items() if r["status"] != "ok"]
    if problems:
        lines += ["Not run: " + "; ".join(f"{n} ({r['error']})" for n, r in problems), ""]
    for name, rec in records.items():
        if rec["status"] != "ok":
            continue
        result = rec["result"]
        text = result.get("markdown") or _generic_markdown(name, result)
        lines += [text.rstrip(), "", f"({name}: {rec['wall_s']:.0f} s)", ""]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small subsets of every benchmark")
    parser.add_argument("--only", nargs="+", choices=MODULES, help="run only these modules")
    parser.add_argument("--out", type=Path, default=OUT_DIR, help="folder for the outputs")
    args = parser.parse_args()
    t0 = time.perf_counter()
    meta: dict[str, Any] = {
        "started": datetime.now(UTC).isoformat(timespec="seconds"),
        "quick": args.quick,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "cpu_count": os.cpu_count(),
        "loadavg_start": [round(v, 2) for v in os.getloadavg()],
        "core_fingerprint_start": core_fingerprint(),
    }
    records: dict[str, dict[str, Any]] = {}
    text = ""
    for name in args.only or MODULES:
        print(f"== benchmark {name}", flush=True)
        records[name] = run_module(name, args.quick)
        status = records[name]["status"]
        if status != "ok":
            print(f"== benchmark {name}: {status}: {records[name]['error']}", flush=True)
        else:
            print(f"== benchmark {name}: done in {records[name]['wall_s']:.0f} s", flush=True)
        meta["wall_s"] = time.perf_counter() - t0
        meta["loadavg_end"] = [round(v, 2) for v in os.getloadavg()]
        meta["core_fingerprint_end"] = core_fingerprint()
        text = _write(args.out, records, meta)
    print(text)
    print(f"wrote {args.out / 'results.json'} and {args.out / 'report.md'}")
    sys.exit(1 if any(r["status"] == "failed" for r in records.values()) else 0)


if __name__ == "__main__":
    main()
