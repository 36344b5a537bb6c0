"""Accuracy: the seed paper's experiment matrix (Sec. 4) and a tube scenario, scored against truth.

Corridor (the paper's test site, default scene): square pillars of 5, 10 and 15 cm moved by 2.5
or 5 cm along x or 5 or 10 cm along y, and unchanged runs; 20 and 40 Hz; 0.3, 0.5, 1.0, 1.7 m/s;
the comparison run carries the mover errors of a real one (0.2 % encoder scale, 3 cm start offset,
0.3 degree mount yaw). Moves along y: *all three pillars move by the same shift in one run*
(they stand 3.5 m apart, far beyond any detection's reach, so one run scores three changes at a
third of the cost). Moves along x: *one pillar per run*, because three pillars moved alike along
x pull the along-track registration with them (measured: about 35 mm of registration error
instead of 5-10 mm at 0.3 m/s, 20 Hz), which would score the registration, not the detection. A
stretch row moves them by 1 cm (the same split).

Tube (SceneParams(kind="tube"), 360-degree view): foreign objects of 5 and 10 cm on the guideway,
bracket_L02 removed, one bracket shifted 3 cm along x and one 3 cm along the wall, all in one
changed run; and unchanged runs; 0.3 and 1.0 m/s at 20 Hz.

Scores (benchmarks/evaluate.py): a change is found when an anomaly's box grown by 5 cm meets its
truth box before or after; an anomaly matching no change is a false alarm, named by the part it
sits on; registration error is the RMS of |A_est p - A_true p| over the comparison points and over
the comparison points on fixtures; time is ``timings_s["total"]`` of
``tubewatch.compare.pipeline.compare``.

Run: ``python -m benchmarks.bench_accuracy [--quick] [--out results.json]``.
"""

from __future__ import annotations

import argparse
import statistics
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.evaluate import (
    category_points,
    core_fingerprint,
    emit,
    fmt,
    is_samplable,
    line_spacing_m,
    mapping_error_m,
    markdown_table,
    score_run,
)
from tubewatch.compare.pipeline import PipelineParams, compare
from tubewatch.simulate import (
    Change,
    MoverParams,
    Part,
    SceneParams,
    SensorParams,
    SimulationParams,
    scene_parts,
    simulate_pair,
)
from tubewatch.simulate.families import EVALUATION_SEED_START

PILLARS = {"pillar_05": 0.05, "pillar_10": 0.10, "pillar_15": 0.15}
SHIFTS: dict[str, tuple[float, float, float]] = {
    "x+2.5cm": (0.025, 0.0, 0.0),
    "x+5cm": (0.05, 0.0, 0.0),
    "y+5cm": (0.0, 0.05, 0.0),
    "y+10cm": (0.0, 0.10, 0.0),
}
STRETCH_SHIFTS: dict[str, tuple[float, float, float]] = {
    "x+1cm": (0.01, 0.0, 0.0),
    "y+1cm": (0.0, 0.01, 0.0),
}
RATES_HZ = (20.0, 40.0)
SPEEDS_MPS = (0.3, 0.5, 1.0, 1.7)
UNCHANGED_SEEDS = 2
TUBE_SPEEDS_MPS = (0.3, 1.0)
COMPARISON_MOVER = {
    "encoder_scale_error": 0.002,
    "start_offset_m": 0.03,
    "mount_yaw_error_deg": 0.3,
}
GUIDEWAY_TOP_Z_M = 0.15  # tube scene: beam centre z 0.05, height 0.2
REG_SAMPLE = 200_000


@dataclass(frozen=True)
class Cell:
    """One simulated pair of the matrix."""

    scene: str  # corridor | tube
    label: str  # the shift's name, "changed" (tube) or "unchanged"
    rotation_hz: float
    speed_mps: float
    seed: int
    changes: tuple[Change, ...]
    stretch: bool = False

    def params(self) -> SimulationParams:
        fov = 360.0 if self.scene == "tube" else 180.0
        return SimulationParams(
            scene=SceneParams(kind=self.scene),  # type: ignore[arg-type]
            sensor=SensorParams(rotation_hz=self.rotation_hz, fov_deg=fov, range_noise_m=0.01),
            reference_mover=MoverParams(speed_mps=self.speed_mps),
            comparison_mover=MoverParams(speed_mps=self.speed_mps, **COMPARISON_MOVER),
            changes=self.changes,
            seed=self.seed,
        )

    @property
    def name(self) -> str:
        which = f" {self.changes[0].name}" if len(self.changes) == 1 else ""
        return (
            f"{self.scene} {self.label}{which} {self.rotation_hz:g} Hz {self.speed_mps:g} m/s "
            f"s{self.seed}"
        )


def _pillar_runs(shift: tuple[float, float, float], quick: bool) -> list[tuple[Change, ...]]:
    """The change sets of one shift: all pillars at once along y, one pillar per run along x
    (see the module docstring); quick: pillar_10 alone along x."""
    if shift[0] == 0.0:
        return [tuple(Change(kind="move", target=p, displacement_m=shift) for p in PILLARS)]
    pillars = ("pillar_10",) if quick else tuple(PILLARS)
    return [(Change(kind="move", target=p, displacement_m=shift),) for p in pillars]


def corridor_cells(quick: bool = False) -> list[Cell]:
    """The paper's matrix (quick: 1.0 m/s only, two shifts, no stretch row), on evaluation
    seeds; plus all three pillars moved 25 mm along x in one run (at 40 Hz, 0.3 and 0.5 m/s),
    the case that pulls an along-track fit that trusts the pillars."""
    rates, speeds = (RATES_HZ, (1.0,)) if quick else (RATES_HZ, SPEEDS_MPS)
    shifts = {k: SHIFTS[k] for k in ("x+2.5cm", "y+5cm")} if quick else SHIFTS
    cells: list[Cell] = []
    seed = EVALUATION_SEED_START + 300_000
    for hz in rates:
        for v in speeds:
            labelled = [(label, shift, False) for label, shift in shifts.items()]
            if not quick:
                labelled += [(label, shift, True) for label, shift in STRETCH_SHIFTS.items()]
            for label, shift, stretch in labelled:
                for changes in _pillar_runs(shift, quick):
                    cells.append(Cell("corridor", label, hz, v, seed, changes, stretch=stretch))
                    seed += 1
            for _ in range(1 if quick else UNCHANGED_SEEDS):
                cells.append(Cell("corridor", "unchanged", hz, v, seed, ()))
                seed += 1
    if not quick:
        together = tuple(
            Change(kind="move", target=p, displacement_m=SHIFTS["x+2.5cm"]) for p in PILLARS
        )
        for v in (0.3, 0.5):
            cells.append(Cell("corridor", "x+2.5cm all three", 40.0, v, seed, together))
            seed += 1
    return cells


def tube_changes() -> tuple[Change, ...]:
    """5 and 10 cm objects on the guideway, bracket_L02 gone, two brackets shifted by 3 cm."""
    parts = {p.name: p for p in scene_parts(SceneParams(kind="tube"))}
    along_wall = parts["bracket_L06"].rotation()[:, 2]  # the bracket's own z: along the wall
    objects = [("debris_05", 0.05, 3.0, 0.10), ("debris_10", 0.10, 12.0, -0.15)]
    changes = [
        Change(
            kind="add",
            part=Part(
                name=name,
                category="object",
                centre_m=(x, y, GUIDEWAY_TOP_Z_M + size / 2),
                size_m=(size, size, size),
            ),
        )
        for name, size, x, y in objects
    ]
    changes.append(Change(kind="remove", target="bracket_L02"))
    changes.append(Change(kind="move", target="bracket_R05", displacement_m=(0.03, 0.0, 0.0)))
    d = tuple(float(v) for v in 0.03 * along_wall)
    changes.append(Change(kind="move", target="bracket_L06", displacement_m=d))  # type: ignore[arg-type]
    return tuple(changes)


def tube_cells(quick: bool = False) -> list[Cell]:
    speeds = (1.0,) if quick else TUBE_SPEEDS_MPS
    cells: list[Cell] = []
    for k, v in enumerate(speeds):
        seed = EVALUATION_SEED_START + 400_000 + 2 * k
        cells.append(Cell("tube", "changed", 20.0, v, seed, tube_changes()))
        cells.append(Cell("tube", "unchanged", 20.0, v, seed + 1, ()))
    return cells


def _change_size_and_x_move(change: Change, parts: dict[str, Part]) -> tuple[float, float]:
    """(object size along x, move along x) for the samplable rule."""
    part = change.part if change.part is not None else parts[str(change.target)]
    size = float(np.ptp(part.corners()[:, 0]))
    return size, float(change.displacement_m[0]) if change.kind == "move" else 0.0


def run_cell(cell: Cell, params: PipelineParams = PipelineParams()) -> dict[str, Any]:
    """Simulate, compare, score one cell; returns a JSON-ready record."""
    sim = cell.params()
    t0 = time.perf_counter()
    pair = simulate_pair(sim)
    sim_s = time.perf_counter() - t0
    result = compare(pair.reference, pair.comparison, params)
    parts = {p.name: p for p in scene_parts(sim.scene)}
    samplable = {}
    for change in cell.changes:
        size, move_x = _change_size_and_x_move(change, parts)
        samplable[change.name] = is_samplable(cell.speed_mps, cell.rotation_hz, size, move_x)
    score = score_run(result.anomalies, pair.truth, sim.scene.length_m, samplable=samplable)

    A_true = np.asarray(pair.truth["A_reference_comparison_true"])
    T_est = result.registration.T_reference_comparison
    pts = pair.comparison.points
    finite = np.isfinite(pts).all(axis=1)
    rng = np.random.default_rng(cell.seed)
    all_pts = pts[finite]
    sample = all_pts[rng.choice(len(all_pts), min(len(all_pts), REG_SAMPLE), replace=False)]
    fixtures = category_points(pts, pair.comparison_labels, pair.comparison_run.parts, "fixture")
    record = {
        "cell": cell.name,
        "scene": cell.scene,
        "label": cell.label,
        "stretch": cell.stretch,
        "rotation_hz": cell.rotation_hz,
        "speed_mps": cell.speed_mps,
        "line_spacing_m": line_spacing_m(cell.speed_mps, cell.rotation_hz),
        "seed": cell.seed,
        "n_points": [len(pair.reference), len(pair.comparison)],
        "score": score.to_json_dict(),
        "registration_error_mm": 1000 * mapping_error_m(T_est, A_true, sample),
        "registration_error_fixtures_mm": 1000 * mapping_error_m(T_est, A_true, fixtures),
        "registration_rmse_mm": 1000 * result.registration.rmse_m,
        "degenerate_axes": list(result.registration.degenerate_axes),
        "compare_s": result.timings_s["total"],
        "unconfirmed": result.unconfirmed_changes,
        "timings_s": dict(result.timings_s),
        "simulate_s": sim_s,
        "anomalies": [
            {"kind": a.kind, "bbox_min": a.bbox_min, "bbox_max": a.bbox_max, "n_points": a.n_points}
            for a in result.anomalies
        ],
    }
    return record


def _progress(i: int, n: int, rec: dict[str, Any]) -> None:
    s = rec["score"]
    found = f"{sum(c['found'] for c in s['changes'])}/{len(s['changes'])}"
    fas = ", ".join(fa["on_part"] for fa in s["false_alarms"]) or "-"
    print(
        f"[accuracy {i + 1}/{n}] {rec['cell']}: found {found}, false alarms "
        f"{s['n_false_alarms']} ({fas}), reg {rec['registration_error_mm']:.1f} mm, "
        f"compare {rec['compare_s']:.2f} s",
        flush=True,
    )


def _cell_text(change: dict[str, Any]) -> str:
    mark = "".join(k[0] for k in change["kinds_found"]) if change["found"] else ""
    text = f"yes ({mark})" if change["found"] else "**no**"
    return text if change["samplable"] else f"{text} ns"


def _fa_rate(records: list[dict[str, Any]]) -> tuple[int, float, float | None]:
    n = sum(r["score"]["n_false_alarms"] for r in records)
    length = sum(r["score"]["scan_length_m"] for r in records)
    return n, length, (100 * n / length if length else None)


def _corridor_tables(records: list[dict[str, Any]]) -> str:
    cols = sorted({(r["rotation_hz"], r["speed_mps"]) for r in records})
    header = ["pillar", "shift"] + [f"{hz:g} Hz {v:g} m/s" for hz, v in cols]
    rows = []
    labels = [k for k in (*SHIFTS, *STRETCH_SHIFTS) if any(r["label"] == k for r in records)]
    for label in labels:
        for pillar in PILLARS:
            row = [pillar, label + (" (stretch)" if label in STRETCH_SHIFTS else "")]
            for hz, v in cols:
                texts = [
                    _cell_text(c)
                    for r in records
                    if r["label"] == label and (r["rotation_hz"], r["speed_mps"]) == (hz, v)
                    for c in r["score"]["changes"]
                    if c["object"] == pillar
                ]
                row.append(", ".join(texts) or "-")
            rows.append(row)
    recall = markdown_table(header, rows)

    per_col = []
    for hz, v in cols:
        rs = [r for r in records if (r["rotation_hz"], r["speed_mps"]) == (hz, v)]
        unchanged = [r for r in rs if r["label"] == "unchanged"]
        changed = [r for r in rs if r["label"] != "unchanged"]
        n_u, len_u, rate_u = _fa_rate(unchanged)
        n_c, len_c, rate_c = _fa_rate(changed)
        per_col.append(
            [
                f"{hz:g} Hz {v:g} m/s",
                f"{1000 * line_spacing_m(v, hz):.1f}",
                f"{statistics.median(r['n_points'][1] for r in rs) / 1e6:.2f}",
                f"{fmt(rate_u)} ({n_u} in {len_u:g} m)",
                f"{fmt(rate_c)} ({n_c} in {len_c:g} m)",
                fmt(statistics.median(r["registration_error_mm"] for r in rs)),
                fmt(max(r["registration_error_mm"] for r in rs)),
                fmt(statistics.median(r["registration_error_fixtures_mm"] for r in rs)),
                fmt(statistics.median(r["compare_s"] for r in rs), 2),
            ]
        )
    header2 = [
        "rate, speed",
        "line spacing mm",
        "points (M)",
        "FA/100 m unchanged",
        "FA/100 m changed",
        "reg err mm (median)",
        "reg err mm (max)",
        "reg err at fixtures mm",
        "compare s (median)",
    ]
    return recall + "\n\n" + markdown_table(header2, per_col)


def _tube_table(records: list[dict[str, Any]]) -> str:
    rows = []
    for r in records:
        changes = ", ".join(f"{c['object']}: {_cell_text(c)}" for c in r["score"]["changes"]) or "-"
        fas = r["score"]["false_alarms"]
        rows.append(
            [
                f"{r['label']} {r['speed_mps']:g} m/s",
                f"{r['n_points'][1] / 1e6:.2f}",
                changes,
                f"{len(fas)} ({fmt(r['score']['false_alarms_per_100m'])}/100 m)"
                + (": " + ", ".join(sorted({fa["on_part"] for fa in fas})) if fas else ""),
                fmt(r["registration_error_mm"]),
                fmt(r["registration_error_fixtures_mm"]),
                fmt(r["compare_s"], 2),
            ]
        )
    header = [
        "run",
        "points (M)",
        "changes found",
        "false alarms",
        "reg err mm",
        "at fixtures mm",
        "compare s",
    ]
    return markdown_table(header, rows)


def _scene_summary(records: list[dict[str, Any]]) -> dict[str, Any]:
    main = [r for r in records if not r["stretch"] and r["label"] != "unchanged"]
    samplable = [(r, c) for r in main for c in r["score"]["changes"] if c["samplable"]]
    missed = [f"{c['object']} {r['cell']}" for r, c in samplable if not c["found"]]
    n_u, len_u, rate_u = _fa_rate([r for r in records if r["label"] == "unchanged"])
    n_c, len_c, rate_c = _fa_rate([r for r in records if r["label"] != "unchanged"])
    stretch = [(r, c) for r in records if r["stretch"] for c in r["score"]["changes"]]
    fa_parts: dict[str, int] = {}
    for r in records:
        for fa in r["score"]["false_alarms"]:
            fa_parts[fa["on_part"]] = fa_parts.get(fa["on_part"], 0) + 1
    slow40 = [
        c
        for r in main
        if r["rotation_hz"] == 40.0 and r["speed_mps"] <= 0.5
        for c in r["score"]["changes"]
    ]
    return {
        "runs": len(records),
        "paper_40hz_to_0_5_found": sum(c["found"] for c in slow40),
        "paper_40hz_to_0_5_changes": len(slow40),
        "unconfirmed": sum(r.get("unconfirmed", 0) for r in records),
        "samplable_changes": len(samplable),
        "samplable_found": len(samplable) - len(missed),
        "samplable_missed": missed,
        "all_changes": sum(len(r["score"]["changes"]) for r in main),
        "all_found": sum(c["found"] for r in main for c in r["score"]["changes"]),
        "stretch_found": sum(c["found"] for _, c in stretch),
        "stretch_changes": len(stretch),
        "stretch_samplable_found": sum(c["found"] for _, c in stretch if c["samplable"]),
        "stretch_samplable": sum(bool(c["samplable"]) for _, c in stretch),
        "false_alarms_unchanged": n_u,
        "unchanged_length_m": len_u,
        "false_alarms_per_100m_unchanged": rate_u,
        "false_alarms_changed": n_c,
        "changed_length_m": len_c,
        "false_alarms_per_100m_changed": rate_c,
        "false_alarms_by_part": dict(sorted(fa_parts.items(), key=lambda kv: -kv[1])),
        "registration_error_mm_median": statistics.median(
            r["registration_error_mm"] for r in records
        ),
        "registration_error_mm_max": max(r["registration_error_mm"] for r in records),
        "compare_s_median": statistics.median(r["compare_s"] for r in records),
    }


def summarise(records: list[dict[str, Any]]) -> dict[str, Any]:
    """Per scene, the goal: every samplable change of 25 mm or more found (the stretch row of
    1 cm apart); 0 false alarms per 100 m on unchanged runs."""
    out = {}
    for scene in ("corridor", "tube"):
        rs = [r for r in records if r["scene"] == scene]
        if rs:
            out[scene] = _scene_summary(rs)
    return out


def _goal_text(name: str, s: dict[str, Any]) -> list[str]:
    found_ok = s["samplable_found"] == s["samplable_changes"]
    fa_ok = s["false_alarms_unchanged"] == 0
    text = (
        f"**{name}** goal, changes >= 25 mm found wherever samplable: **{s['samplable_found']} / "
        f"{s['samplable_changes']}** ({'met' if found_ok else 'NOT met'}); including not "
        f"samplable: {s['all_found']} / {s['all_changes']}. Goal, 0 FA per 100 m on unchanged "
        f"runs: **{fmt(s['false_alarms_per_100m_unchanged'])}** ({s['false_alarms_unchanged']} "
        f"in {s['unchanged_length_m']:g} m; {'met' if fa_ok else 'NOT met'}); changed runs "
        f"{fmt(s['false_alarms_per_100m_changed'])} FA/100 m ({s['false_alarms_changed']} in "
        f"{s['changed_length_m']:g} m). Registration error median "
        f"{fmt(s['registration_error_mm_median'])} mm, "
        f"max {fmt(s['registration_error_mm_max'])} mm."
    )
    if s["paper_40hz_to_0_5_changes"]:
        text += (
            f" The paper's matrix at 40 Hz up to 0.5 m/s: {s['paper_40hz_to_0_5_found']} / "
            f"{s['paper_40hz_to_0_5_changes']} found."
        )
    text += f" Unconfirmed single-line changes (not raised): {s['unconfirmed']}."
    if s["stretch_changes"]:
        text += (
            f" Stretch (1 cm): {s['stretch_found']} / {s['stretch_changes']} found "
            f"({s['stretch_samplable_found']} / {s['stretch_samplable']} of the samplable)."
        )
    lines = [text, ""]
    if s["samplable_missed"]:
        lines += [f"Missed although samplable: {'; '.join(s['samplable_missed'])}", ""]
    if s["false_alarms_by_part"]:
        parts = ", ".join(f"{k} {v}" for k, v in s["false_alarms_by_part"].items())
        lines += [f"False alarms by the part they sit on: {parts}", ""]
    return lines


def markdown(records: list[dict[str, Any]], summary: dict[str, Any]) -> str:
    corridor = [r for r in records if r["scene"] == "corridor"]
    tube = [r for r in records if r["scene"] == "tube"]
    lines = [
        "## Accuracy: the paper's matrix (corridor) and the tube scenario",
        "",
        "Moves along y: all three pillars in one run; along x: one pillar per run. Cells: "
        "**yes (kinds found: d displaced, a appeared, m missing)** or **no**; `ns` = not "
        "samplable (line spacing = speed / rate not smaller than the pillar, or, for a move "
        "along x, than the move). FA = false alarms.",
        "",
    ]
    if corridor:
        lines += [_corridor_tables(corridor), "", *_goal_text("Corridor", summary["corridor"])]
    if tube:
        lines += ["### Tube (360 deg, 20 Hz)", "", _tube_table(tube), ""]
        lines += _goal_text("Tube", summary["tube"])
    return "\n".join(lines)


def run(quick: bool = False, paper_only: bool = False) -> dict[str, Any]:
    """Every cell of the matrix and the tube scenario (``paper_only``: the cells of the paper's
    own result, 40 Hz up to 0.5 m/s); returns records, summary and markdown."""
    fingerprint = core_fingerprint()
    cells = corridor_cells(quick) + tube_cells(quick)
    if paper_only:
        cells = [
            c
            for c in cells
            if c.scene == "corridor" and c.rotation_hz == 40.0 and c.speed_mps <= 0.5
        ]
    records = []
    t0 = time.perf_counter()
    for i, cell in enumerate(cells):
        rec = run_cell(cell)
        records.append(rec)
        _progress(i, len(cells), rec)
    summary = summarise(records)
    return {
        "benchmark": "accuracy",
        "quick": quick,
        "wall_s": time.perf_counter() - t0,
        "core_fingerprint": fingerprint,
        "summary": summary,
        "cells": records,
        "markdown": markdown(records, summary) + f"\n\n(core fingerprint {fingerprint})",
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a few cells only")
    parser.add_argument(
        "--paper", action="store_true", help="only the paper's cells: 40 Hz, up to 0.5 m/s"
    )
    parser.add_argument("--out", type=Path, help="write the JSON results here")
    args = parser.parse_args()
    emit(run(quick=args.quick, paper_only=args.paper), args.out)


if __name__ == "__main__":
    main()
