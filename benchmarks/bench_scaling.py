"""Scaling: TubeWatch's compare against the size of the pair, and the whole command's time.

Cost against size. ``tubewatch.compare.pipeline.compare(ref, cmp, PipelineParams())`` on
bench_speed's corridor pair (pillar_10 moved 5 cm along x, the comparison mover with its usual
errors, 20 Hz, 180 deg, seed 7) made larger three ways:

- points: a 15 m corridor at 0.3 m/s with the pulse rate 20, 40, 80, 160 and 320 kHz: about
  0.5, 1, 2, 4 and 8 M points a scan, more points on each line, lines 15 mm apart throughout;
- length: 15, 30, 60 and 120 m at 40 kHz and 0.3 m/s (about 67,000 points a metre): 1 to 8 M
  points a scan, more lines of the same kind;
- speed: a 15 m corridor at 75 kHz with the mover at 1.125, 0.5625, 0.28125, 0.140625 and
  0.0703125 m/s: the same five sizes by more lines a metre (56 mm down to 3.5 mm apart), the way
  the real sensor's density changes.

A case that two sweeps share (15 m at 40 kHz) is simulated and timed once. Each case is
simulated in this process and written as PCD to a temporary folder; a fresh subprocess
(``--worker``) reads the pair, runs one untimed warm-up on the pair's first 2 m (bench_speed's),
then ``repeats`` timed runs. Reported per case: the median of ``timings_s["total"]`` and of the
wall time around ``compare``, the process's peak RSS (VmHWM, bench_speed's ``_rss_mb``) and its
RSS after loading, and MB per million points (peak minus after-load, and peak). Points are per
scan (the mean of the two scans). Per sweep, the exponent b of time = a * points^b by least
squares on log-log (goal: b <= 1.1), the same for each stage and for the working memory, and the
exponent between neighbouring sizes. Each case's detections are scored against the truth (one
moved pillar) with benchmarks.evaluate, so accuracy is seen not to collapse with size.

The whole process. On bench_speed's corridor pair (1.87 M points a scan, PCD files), the wall
time of ``tubewatch compare REF CMP --threshold 0.02 --json OUT`` from its start to its JSON
written, against ``python -m benchmarks.baseline_open3d REF CMP --variant fpfh|prior --json OUT``
(the paper's method done plainly with Open3D: imports, reading, method, JSON), each a
subprocess, three alternating rounds, medians.

The machine is shared: the load average is recorded at the start and end and per case; quote
medians and ratios. A log-log plot of time and memory against points goes to the output folder.

Run: ``python -m benchmarks.bench_scaling [--quick] [--only points length speed process]
[--out results.json]`` (quick: 0.5, 1 and 2 M points and 15 and 30 m, one run each, no speed
sweep, the quick corridor for the whole process, one round).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.bench_speed import pair_params
from benchmarks.bench_speed import worker as speed_worker
from benchmarks.evaluate import (
    SimpleDetection,
    core_fingerprint,
    emit,
    fmt,
    mapping_error_m,
    markdown_table,
    score_run,
)
from tubewatch.io import write_point_cloud
from tubewatch.simulate import SceneParams, SensorParams, SimulationParams, simulate_pair

ROOT = Path(__file__).resolve().parent.parent
OUT_DIR = Path(__file__).resolve().parent / "out"
GOAL_EXPONENT = 1.1
SWEEPS = ("points", "length", "speed")
PARTS = (*SWEEPS, "process")
PROCESS_METHODS = ("tubewatch", "open3d-fpfh", "open3d-prior")
PROCESS_ROUNDS = 3
REG_SAMPLE = 200_000


@dataclass(frozen=True)
class Case:
    """One size: the corridor pair at a length, pulse rate and mover speed."""

    length_m: float
    pulse_rate_hz: float
    speed_mps: float
    repeats: int

    @property
    def key(self) -> str:
        return f"{self.length_m:g}m-{self.pulse_rate_hz / 1000:g}kHz-{self.speed_mps:g}mps"

    @property
    def expected_mpoints(self) -> float:
        """Million beams a scan fires inside its field of view (a little above the points)."""
        fov = SensorParams().fov_deg / 360.0
        return self.length_m / self.speed_mps * self.pulse_rate_hz * fov / 1e6

    def params(self) -> SimulationParams:
        base = pair_params("corridor")
        return base.model_copy(
            update={
                "scene": SceneParams(length_m=self.length_m),
                "sensor": SensorParams(pulse_rate_hz=self.pulse_rate_hz),
                "reference_mover": base.reference_mover.model_copy(
                    update={"speed_mps": self.speed_mps}
                ),
                "comparison_mover": base.comparison_mover.model_copy(
                    update={"speed_mps": self.speed_mps}
                ),
            }
        )


def _case(length_m: float, pulse_rate_hz: float, speed_mps: float, quick: bool) -> Case:
    """A case with its repeats: 3, 2 from about 8 M points on, 1 in quick mode."""
    size = Case(length_m, pulse_rate_hz, speed_mps, 1).expected_mpoints
    return Case(length_m, pulse_rate_hz, speed_mps, 1 if quick else (3 if size < 5.0 else 2))


def sweeps(quick: bool, wanted: Sequence[str] = SWEEPS) -> dict[str, list[Case]]:
    """The cases of each sweep (module docstring); quick: the small sizes only, one run each,
    no speed sweep."""
    scales = (0.25, 0.5, 1.0) if quick else (0.25, 0.5, 1.0, 2.0, 4.0)  # x 2 M points
    lengths = (15.0, 30.0) if quick else (15.0, 30.0, 60.0, 120.0)
    out = {
        "points": [_case(15.0, 80_000.0 * s, 0.3, quick) for s in scales],
        "length": [_case(length, 40_000.0, 0.3, quick) for length in lengths],
        "speed": [] if quick else [_case(15.0, 75_000.0, 0.28125 / s, quick) for s in scales],
    }
    return {name: cases for name, cases in out.items() if name in wanted and cases}


# --- the worker: one size in a fresh process -------------------------------------------------


def worker(reference: Path, comparison: Path, repeats: int) -> dict[str, Any]:
    """Read the pair, warm up on its head, time ``compare`` ``repeats`` times: bench_speed's
    worker for TubeWatch, its detections as ``anomalies``."""
    record = speed_worker("tubewatch", reference, comparison, repeats)
    record["anomalies"] = record.pop("detections")
    record["unconfirmed_changes"] = record["extra"]["unconfirmed_changes"]
    return record


def _run_worker(files: dict[str, Path], repeats: int, out: Path) -> dict[str, Any]:
    cmd = [
        sys.executable, "-m", "benchmarks.bench_scaling", "--worker",
        "--reference", str(files["reference"]), "--comparison", str(files["comparison"]),
        "--repeats", str(repeats), "--out", str(out),
    ]  # fmt: skip
    # From the checkout, so ``benchmarks`` and ``tubewatch`` are this checkout's.
    subprocess.run(cmd, cwd=ROOT, check=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
    record: dict[str, Any] = json.loads(out.read_text())
    return record


# --- progress: tqdm when installed, else lines on stderr ------------------------------------


class _Progress:
    """A bar over work units (million points times runs), so its estimate of what is left means
    something; the stage shows after it."""

    def __init__(self, total: float, desc: str) -> None:
        try:
            from tqdm import tqdm
        except ImportError:
            self._bar = None
        else:
            self._bar = tqdm(
                total=round(total, 1),
                desc=desc,
                file=sys.stderr,
                bar_format="{desc}: {percentage:3.0f}%|{bar}| {elapsed}<{remaining}{postfix}",
            )
        self.desc, self.done, self.total, self.t0 = desc, 0.0, total, time.perf_counter()

    def stage(self, text: str) -> None:
        if self._bar is not None:
            self._bar.set_postfix_str(text)
        else:
            elapsed = time.perf_counter() - self.t0
            print(
                f"[{self.desc}] {100 * self.done / self.total:3.0f}% {elapsed:6.0f} s: {text}",
                file=sys.stderr,
                flush=True,
            )

    def advance(self, units: float) -> None:
        self.done += units
        if self._bar is not None:
            self._bar.update(round(units, 1))

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()


@contextmanager
def _progress(total: float, desc: str) -> Iterator[_Progress]:
    bar = _Progress(total, desc)
    try:
        yield bar
    finally:
        bar.close()


# --- the parent: simulate, time, score, fit --------------------------------------------------


def _load() -> list[float]:
    return [round(v, 2) for v in os.getloadavg()]


def time_case(case: Case, tmp: Path, bar: _Progress) -> dict[str, Any]:
    """Simulate the case's pair, time it in a worker, score its detections."""
    sim = case.params()
    bar.stage(f"{case.key}: simulating")
    pair = simulate_pair(sim)
    folder = tmp / case.key
    folder.mkdir()
    files = {"reference": folder / "reference.pcd", "comparison": folder / "comparison.pcd"}
    write_point_cloud(files["reference"], pair.reference)
    write_point_cloud(files["comparison"], pair.comparison)
    truth = pair.truth
    pts = pair.comparison.points
    sample = pts[np.random.default_rng(0).choice(len(pts), min(len(pts), REG_SAMPLE), False)]
    del pair, pts  # the worker's memory is measured, but the machine's is shared
    points_m = (truth["n_points"]["reference"] + truth["n_points"]["comparison"]) / 2e6
    bar.advance(points_m)
    bar.stage(f"{case.key}: {points_m:.2f} M points, {case.repeats} run(s)")
    load = _load()
    rec = _run_worker(files, case.repeats, folder / "worker.json")
    shutil.rmtree(folder)
    bar.advance(points_m * (case.repeats + 1))
    points = sum(rec["n_points"]) / 2
    working = rec["peak_rss_mb"] - rec["rss_after_load_mb"]
    dets = [
        SimpleDetection(a["kind"], tuple(a["bbox_min"]), tuple(a["bbox_max"]))
        for a in rec.pop("anomalies")
    ]
    score = score_run(dets, truth, case.length_m)
    A = np.asarray(truth["A_reference_comparison_true"])
    stage_names = [k for k in rec["stages_s"][0] if k != "total"]
    return {
        **asdict(case),
        "key": case.key,
        "rotation_hz": sim.sensor.rotation_hz,
        "line_spacing_mm": 1000 * case.speed_mps / sim.sensor.rotation_hz,
        "points": points,
        "loadavg_at_start": load,
        **rec,
        "median_s": statistics.median(rec["total_s"]),
        "median_wall_s": statistics.median(rec["wall_s"]),
        "stages_median_s": {
            k: statistics.median(s[k] for s in rec["stages_s"]) for k in stage_names
        },
        "working_mb": working,
        "mb_per_mpoint_working": working / (points / 1e6),
        "mb_per_mpoint_peak": rec["peak_rss_mb"] / (points / 1e6),
        "accuracy": {
            "anomalies": score.n_detections,
            "found": score.n_found,
            "changes": len(score.changes),
            "false_alarms": len(score.false_alarms),
            "false_alarm_parts": sorted({fa.on_part for fa in score.false_alarms}),
            "registration_error_mm": 1000
            * mapping_error_m(np.asarray(rec["T_reference_comparison"]), A, sample),
        },
    }


@dataclass(frozen=True)
class PowerFit:
    """y = a * x^b, least squares on log y against log x; ``local``: the slope between each
    pair of neighbouring sizes."""

    a: float
    b: float
    r2: float
    n: int
    local: tuple[float, ...]


def fit_power(x: Sequence[float], y: Sequence[float]) -> PowerFit:
    """Fit y = a * x^b to positive x, y (at least two distinct x)."""
    order = np.argsort(np.asarray(x, dtype=np.float64))
    lx = np.log(np.asarray(x, dtype=np.float64)[order])
    ly = np.log(np.asarray(y, dtype=np.float64)[order])
    b, log_a = np.polyfit(lx, ly, 1)
    residual = ly - (log_a + b * lx)
    spread = float(np.sum((ly - ly.mean()) ** 2))
    r2 = 1.0 - float(np.sum(residual**2)) / spread if spread > 0 else 1.0
    local = tuple(float(v) for v in np.diff(ly) / np.diff(lx))
    return PowerFit(float(math.exp(log_a)), float(b), r2, len(lx), local)


def fit_sweep(cases: list[dict[str, Any]]) -> dict[str, Any]:
    """Exponents of one sweep: the total, the wall time, each stage, the working memory."""
    points = [c["points"] for c in cases]
    out: dict[str, Any] = {
        "time": asdict(fit_power(points, [c["median_s"] for c in cases])),
        "wall": asdict(fit_power(points, [c["median_wall_s"] for c in cases])),
        "working_memory": asdict(fit_power(points, [max(c["working_mb"], 1.0) for c in cases])),
        "peak_memory": asdict(fit_power(points, [c["peak_rss_mb"] for c in cases])),
        "stages_b": {},
    }
    for stage in cases[0]["stages_median_s"]:
        values = [c["stages_median_s"][stage] for c in cases]
        if min(values) > 0:
            out["stages_b"][stage] = fit_power(points, values).b
    out["goal_met"] = out["time"]["b"] <= GOAL_EXPONENT
    return out


def plot(result: dict[str, Any], path: Path) -> str | None:
    """Time and peak memory against points, log-log; None (and nothing written) without
    matplotlib."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    fig, (ax_t, ax_m) = plt.subplots(1, 2, figsize=(11, 4.5))
    cases = {c["key"]: c for c in result["cases"]}
    for name, keys in result["sweeps"].items():
        rows = sorted((cases[k] for k in keys), key=lambda c: c["points"])
        x = np.array([c["points"] for c in rows]) / 1e6
        fit = result["fits"][name]["time"]
        (dots,) = ax_t.loglog(
            x, [c["median_s"] for c in rows], "o", label=f"{name}: b = {fit['b']:.2f}"
        )
        colour = dots.get_color()
        ax_t.loglog(x, fit["a"] * (x * 1e6) ** fit["b"], "-", alpha=0.5, color=colour)
        ax_m.loglog(x, [c["peak_rss_mb"] for c in rows], "o-", color=colour, label=f"{name}: peak")
        ax_m.loglog(
            x,
            [max(c["working_mb"], 1.0) for c in rows],
            "s--",
            color=colour,
            label=f"{name}: peak - loaded",
        )
    all_x = np.array([c["points"] for c in result["cases"]]) / 1e6
    lo = min(c["median_s"] for c in result["cases"])
    ref_x = np.array([all_x.min(), all_x.max()])
    ax_t.loglog(ref_x, lo * ref_x / ref_x[0], ":", color="black", label="b = 1")
    ax_t.set(xlabel="points per scan (M)", ylabel="compare, median s", title="time")
    ax_m.set(xlabel="points per scan (M)", ylabel="MB (VmHWM)", title="memory")
    from matplotlib.ticker import FixedLocator, LogLocator, NullFormatter, ScalarFormatter

    for ax in (ax_t, ax_m):
        ax.xaxis.set_major_locator(FixedLocator([0.5, 1, 2, 4, 8]))
        ax.yaxis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
        for axis in (ax.xaxis, ax.yaxis):
            axis.set_major_formatter(ScalarFormatter())
            axis.set_minor_formatter(NullFormatter())
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(f"TubeWatch compare against size (core {result['core_fingerprint']})")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return str(path)


# --- the whole process: tubewatch compare against the baseline's command ---------------------


def _command(method: str, ref: Path, cmp: Path, out: Path) -> list[str]:
    if method == "tubewatch":
        exe = Path(sys.executable).with_name("tubewatch")
        head = [str(exe)] if exe.exists() else [sys.executable, "-m", "apps.cli"]
        return [*head, "compare", str(ref), str(cmp), "--threshold", "0.02", "--json", str(out)]
    variant = method.removeprefix("open3d-")
    return [
        sys.executable, "-m", "benchmarks.baseline_open3d", str(ref), str(cmp),
        "--variant", variant, "--threshold", "0.02", "--json", str(out),
    ]  # fmt: skip


def _shown(cmd: list[str]) -> str:
    """A command as a reader would type it: programs by name, not by where they are installed."""
    return " ".join([Path(cmd[0]).name, *cmd[1:]])


def _detections(method: str, doc: dict[str, Any]) -> list[SimpleDetection]:
    found = doc["anomalies"] if method == "tubewatch" else doc["detections"]
    return [SimpleDetection(d["kind"], tuple(d["bbox_min"]), tuple(d["bbox_max"])) for d in found]


def whole_process(quick: bool) -> dict[str, Any]:
    """Wall time of each method's whole command on the corridor pair, alternating rounds."""
    sim = pair_params("corridor", quick)
    rounds = 1 if quick else PROCESS_ROUNDS
    load_start = _load()
    with (
        tempfile.TemporaryDirectory(prefix="tubewatch-scaling-") as d,
        _progress(rounds * len(PROCESS_METHODS) + 1, "scaling: whole process") as bar,
    ):
        tmp = Path(d)
        bar.stage("simulating the corridor pair")
        pair = simulate_pair(sim)
        ref, cmp = tmp / "reference.pcd", tmp / "comparison.pcd"
        write_point_cloud(ref, pair.reference)
        write_point_cloud(cmp, pair.comparison)
        n_points = [len(pair.reference), len(pair.comparison)]
        truth = pair.truth
        del pair
        bar.advance(1)
        runs: dict[str, list[dict[str, Any]]] = {m: [] for m in PROCESS_METHODS}
        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        for r in range(rounds):
            for method in PROCESS_METHODS:
                bar.stage(f"round {r + 1}/{rounds}: {method}")
                out = tmp / f"{method}-{r}.json"
                t0 = time.perf_counter()
                done = subprocess.run(
                    _command(method, ref, cmp, out),
                    cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                    text=True,
                )  # fmt: skip
                wall = time.perf_counter() - t0
                if done.returncode != 0:
                    raise RuntimeError(f"{method} exited {done.returncode}: {done.stderr[-2000:]}")
                doc = json.loads(out.read_text())
                score = score_run(_detections(method, doc), truth, sim.scene.length_m)
                runs[method].append(
                    {
                        "wall_s": wall,
                        "in_process_total_s": doc["timings_s"]["total"],
                        "detections": score.n_detections,
                        "found": score.n_found,
                        "changes": len(score.changes),
                        "false_alarms": len(score.false_alarms),
                    }
                )
                bar.advance(1)
    methods: dict[str, Any] = {}
    for method, rs in runs.items():
        methods[method] = {
            "runs": rs,
            "median_wall_s": statistics.median(r["wall_s"] for r in rs),
            "median_in_process_total_s": statistics.median(r["in_process_total_s"] for r in rs),
        }
        methods[method]["median_outside_compare_s"] = (
            methods[method]["median_wall_s"] - methods[method]["median_in_process_total_s"]
        )
    tw = methods["tubewatch"]["median_wall_s"]
    return {
        "pair": "corridor (quick: 1.0 m/s)" if quick else "corridor",
        "n_points": n_points,
        "file_format": "PCD (binary)",
        "rounds": rounds,
        "commands": {
            m: _shown(_command(m, Path("REF"), Path("CMP"), Path("OUT"))) for m in PROCESS_METHODS
        },
        "methods": methods,
        "ratio_fpfh_to_tubewatch": methods["open3d-fpfh"]["median_wall_s"] / tw,
        "ratio_prior_to_tubewatch": methods["open3d-prior"]["median_wall_s"] / tw,
        "loadavg_start": load_start,
        "loadavg_end": _load(),
    }


# --- report -----------------------------------------------------------------------------------


def markdown(result: dict[str, Any]) -> str:
    lines = ["## Scaling: compare against the size of the pair", ""]
    cases = {c["key"]: c for c in result["cases"]}
    header = [
        "sweep",
        "case",
        "points (M)",
        "line mm",
        "median s (runs)",
        "wall s",
        "peak MB",
        "after load MB",
        "MB / M pts (peak - loaded)",
        "MB / M pts (peak)",
        "anomalies",
        "found",
        "FA",
        "reg err mm",
    ]
    rows = []
    for name, keys in result["sweeps"].items():
        for c in sorted((cases[k] for k in keys), key=lambda c: c["points"]):
            acc = c["accuracy"]
            rows.append(
                [
                    name,
                    c["key"],
                    f"{c['points'] / 1e6:.2f}",
                    f"{c['line_spacing_mm']:.1f}",
                    f"{c['median_s']:.2f} ({c['repeats']})",
                    f"{c['median_wall_s']:.2f}",
                    f"{c['peak_rss_mb']:.0f}",
                    f"{c['rss_after_load_mb']:.0f}",
                    f"{c['mb_per_mpoint_working']:.0f}",
                    f"{c['mb_per_mpoint_peak']:.0f}",
                    acc["anomalies"],
                    f"{acc['found']}/{acc['changes']}",
                    acc["false_alarms"],
                    fmt(acc["registration_error_mm"]),
                ]
            )
    if rows:
        lines += [markdown_table(header, rows), ""]
    for name, fit in result["fits"].items():
        t = fit["time"]
        lines.append(
            f"- {name}: time = {t['a']:.3g} * points^**{t['b']:.3f}** (R^2 {t['r2']:.3f}, "
            f"{t['n']} sizes; goal b <= {GOAL_EXPONENT}: {'met' if fit['goal_met'] else 'NOT met'})"
            f"; between neighbours {', '.join(f'{v:.2f}' for v in t['local'])}; wall time b "
            f"{fit['wall']['b']:.3f}; working memory b {fit['working_memory']['b']:.3f}; stages b: "
            + ", ".join(f"{k} {v:.2f}" for k, v in fit["stages_b"].items())
        )
    if result.get("plot"):
        lines.append(f"- Plot: {Path(result['plot']).name}.")
    elif result["cases"]:
        lines.append(f"- No plot: {result.get('plot_note', 'matplotlib is not installed')}.")
    proc = result.get("process")
    if proc:
        lines += [
            "",
            f"### Whole process: start to JSON written ({proc['pair']}, "
            f"{proc['n_points'][1] / 1e6:.2f} M points a scan, {proc['file_format']}, "
            f"{proc['rounds']} alternating rounds)",
            "",
        ]
        tw = proc["methods"]["tubewatch"]["median_wall_s"]
        rows2 = []
        for method, m in proc["methods"].items():
            last = m["runs"][-1]
            rows2.append(
                [
                    method,
                    f"{m['median_wall_s']:.2f}",
                    f"{m['median_wall_s'] / tw:.2f}",
                    f"{m['median_in_process_total_s']:.2f}",
                    f"{m['median_outside_compare_s']:.2f}",
                    ", ".join(f"{r['wall_s']:.2f}" for r in m["runs"]),
                    f"{last['found']}/{last['changes']}",
                    last["false_alarms"],
                ]
            )
        lines += [
            markdown_table(
                [
                    "method",
                    "whole process s (median)",
                    "/ TubeWatch's",
                    "method's own total s",
                    "outside it s",
                    "runs s",
                    "found",
                    "FA",
                ],
                rows2,
            ),
            "",
            f"Load average {proc['loadavg_start']} at the start, {proc['loadavg_end']} at the end.",
        ]
    lines += [
        "",
        f"Load average {result['loadavg_start']} at the start, {result['loadavg_end']} at the "
        f"end; core fingerprint {result['core_fingerprint']}.",
    ]
    return "\n".join(lines)


def run(
    quick: bool = False, parts: Sequence[str] = PARTS, out_dir: Path = OUT_DIR
) -> dict[str, Any]:
    """The sweeps and the whole-process part named in ``parts`` (module docstring)."""
    t0 = time.perf_counter()
    result: dict[str, Any] = {
        "benchmark": "scaling",
        "quick": quick,
        "cpu_count": os.cpu_count(),
        "loadavg_start": _load(),
        "core_fingerprint": core_fingerprint(),
        "goal_exponent": GOAL_EXPONENT,
    }
    plan = sweeps(quick, parts)
    unique = {c.key: c for cases in plan.values() for c in cases}
    result["sweeps"] = {name: [c.key for c in cases] for name, cases in plan.items()}
    timed: list[dict[str, Any]] = []
    if unique:
        # Work units for the bar: simulating, warm-up and each run, by million points.
        units = sum(c.expected_mpoints * (c.repeats + 2) for c in unique.values())
        with (
            tempfile.TemporaryDirectory(prefix="tubewatch-scaling-") as d,
            _progress(units, "scaling") as bar,
        ):
            for case in sorted(unique.values(), key=lambda c: c.expected_mpoints):
                rec = time_case(case, Path(d), bar)
                timed.append(rec)
                print(
                    f"[scaling] {case.key}: {rec['points'] / 1e6:.2f} M points, median "
                    f"{rec['median_s']:.2f} s of {[round(v, 2) for v in rec['total_s']]}, peak "
                    f"{rec['peak_rss_mb']:.0f} MB, {rec['accuracy']['anomalies']} anomalies, "
                    f"found {rec['accuracy']['found']}/1, load {rec['loadavg_at_start']}",
                    file=sys.stderr,
                    flush=True,
                )
    result["cases"] = timed
    by_key = {c["key"]: c for c in timed}
    result["fits"] = {
        name: fit_sweep([by_key[k] for k in keys])
        for name, keys in result["sweeps"].items()
        if len(keys) >= 2
    }
    result["plot"] = plot(result, out_dir / "scaling.png") if timed else None
    if timed and result["plot"] is None:
        result["plot_note"] = "matplotlib is not installed"
    if "process" in parts:
        result["process"] = whole_process(quick)
    result["loadavg_end"] = _load()
    result["wall_s"] = time.perf_counter() - t0
    result["markdown"] = markdown(result)
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small sizes, one run each")
    parser.add_argument("--only", nargs="+", choices=PARTS, default=list(PARTS))
    parser.add_argument("--out", type=Path, help="write the JSON results here (the plot beside)")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--reference", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--comparison", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--repeats", type=int, default=3, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        result = worker(args.reference, args.comparison, args.repeats)
        if args.out:
            args.out.write_text(json.dumps(result) + "\n")
        return
    out_dir = args.out.parent if args.out else OUT_DIR
    emit(run(quick=args.quick, parts=args.only, out_dir=out_dir), args.out)


if __name__ == "__main__":
    main()
