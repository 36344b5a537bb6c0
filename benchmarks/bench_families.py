"""Detection on randomised scene families (tubewatch.simulate.families), on evaluation seeds.

Every run is drawn by ``random_scenario(seed)``: its family (corridor, tube, and the held-out
horseshoe), fixtures, scanner, mount, mover errors and changes. Evaluation seeds start at
``EVALUATION_SEED_START``; nothing in the method was tuned on them (tuning uses seeds below it:
``--tuning``). Each pair is compared twice unless ``--geometry`` says otherwise: with the
scanner geometry the simulator knows (given) and with none (estimated from the points).

Scores (benchmarks/evaluate.py): a change is found when an anomaly's box grown by 5 cm meets its
truth box; any other anomaly is a false one. A change is *samplable* when the other scan's lines
are closer than the object's extent along x (and, for a move mostly along x, than the move) and
the scans hold at least ``MIN_VISIBLE_POINTS`` of the object where the change shows. Figures come
with 95 % intervals (Wilson for shares, exact Poisson for rates).

Run: ``python -m benchmarks.bench_families [--quick] [--tuning] [--seeds N] [--out FILE]``.
"""

from __future__ import annotations

import argparse
import math
import time
from typing import Any

import numpy as np
from scipy import stats

from benchmarks.evaluate import core_fingerprint, emit, fmt, markdown_table, score_run
from tubewatch.compare.pipeline import PipelineParams, compare
from tubewatch.scan.geometry import ScannerGeometry
from tubewatch.scan.types import PointCloud
from tubewatch.simulate import simulate_pair
from tubewatch.simulate.families import EVALUATION_SEED_START, Scenario, random_scenario

MIN_VISIBLE_POINTS = 20
SAMPLABLE_TOL_M = 1e-6


def samplable(scn: Scenario, truth: dict[str, Any]) -> dict[str, bool]:
    """Per changed object: can the scan lines sample this change at all (module docstring)?"""
    spacing = scn.line_spacing_m
    by_name = {c["object"]: c for c in truth["changes"]}
    out = {}
    for info in scn.changes:
        t = by_name[info.name]
        ok = spacing < info.size_x_m - SAMPLABLE_TOL_M
        if info.kind == "displaced" and abs(info.move_x_m) > 0.5 * info.magnitude_m:
            ok &= spacing < abs(info.move_x_m) - SAMPLABLE_TOL_M
        need = {"appeared": ("points_after",), "missing": ("points_before",)}.get(
            info.kind, ("points_before", "points_after")
        )
        ok &= all(t[k] >= MIN_VISIBLE_POINTS for k in need)
        out[info.name] = bool(ok)
    return out


def _without_viewpoint(cloud: PointCloud) -> PointCloud:
    return PointCloud(cloud.points, cloud.fields, cloud.origin, cloud.width, cloud.height)


def run_one(
    seed: int,
    geometry: str,
    params: PipelineParams = PipelineParams(),
    *,
    changed: bool | None = None,
    move_m: tuple[float, float] = (0.025, 0.06),
    label: str = "",
) -> dict:
    scn = random_scenario(seed, changed=changed, move_m=move_m)
    t0 = time.perf_counter()
    pair = simulate_pair(scn.params)
    sim_s = time.perf_counter() - t0
    mount = scn.params.sensor.mount.translation_m
    ref, cmp = pair.reference, pair.comparison
    kwargs: dict[str, Any] = {}
    if geometry == "given":
        g = ScannerGeometry(axis_yz_m=(mount[1], mount[2]), source="given")
        kwargs = {"reference_geometry": g, "comparison_geometry": g}
    else:
        ref, cmp = _without_viewpoint(ref), _without_viewpoint(cmp)
    result = compare(ref, cmp, params, **kwargs)
    length = scn.params.scene.length_m
    samp = samplable(scn, pair.truth)
    score = score_run(result.anomalies, pair.truth, length, samplable=samp)
    info = {c.name: c for c in scn.changes}
    axis_err = None
    if result.reference_geometry is not None:
        axis_err = 1000 * float(
            np.hypot(*np.subtract(result.reference_geometry.axis_yz_m, (mount[1], mount[2])))
        )
    return {
        "seed": seed,
        "set": label,
        "family": scn.family,
        "geometry": geometry,
        "description": scn.description,
        "length_m": length,
        "changed": bool(scn.changes),
        "line_spacing_m": scn.line_spacing_m,
        "score": score.to_json_dict(),
        "changes": [
            {
                **c,
                "magnitude_m": info[c["object"]].magnitude_m,
                "move_x_m": info[c["object"]].move_x_m,
                "size_x_m": info[c["object"]].size_x_m,
                # Sampled on two lines or more by both scans: a change then never rests on a
                # single line (which, where lines are sparse, is counted unconfirmed).
                "two_lines": bool(
                    c["samplable"]
                    and info[c["object"]].size_x_m >= 2 * scn.line_spacing_m
                    and (
                        abs(info[c["object"]].move_x_m) <= 0.5 * info[c["object"]].magnitude_m
                        or abs(info[c["object"]].move_x_m) >= 2 * scn.line_spacing_m
                    )
                ),
            }
            for c in score.to_json_dict()["changes"]
        ],
        "unconfirmed": result.unconfirmed_changes,
        "geometry_used": None
        if result.reference_geometry is None
        else result.reference_geometry.model_dump(mode="json"),
        "axis_error_mm": axis_err,
        "registration_notes": list(result.registration.notes),
        "compare_s": result.timings_s["total"],
        "simulate_s": sim_s,
        "n_points": [len(pair.reference), len(pair.comparison)],
    }


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson interval of a share k / n."""
    if n == 0:
        return (math.nan, math.nan)
    p = k / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (max(0.0, centre - half), min(1.0, centre + half))


def poisson_rate(k: int, exposure: float) -> tuple[float, float]:
    """95 % exact interval of a rate with k events over ``exposure``."""
    lo = 0.0 if k == 0 else stats.chi2.ppf(0.025, 2 * k) / 2
    hi = stats.chi2.ppf(0.975, 2 * k + 2) / 2
    return (lo / exposure, hi / exposure)


def summarise(records: list[dict]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for geometry in sorted({r["geometry"] for r in records}):
        rs = [r for r in records if r["geometry"] == geometry]
        unchanged = [r for r in rs if not r["changed"]]
        fa_u = sum(r["score"]["n_false_alarms"] for r in unchanged)
        km_u = sum(r["length_m"] for r in unchanged) / 1000
        fa_all = sum(r["score"]["n_false_alarms"] for r in rs)
        km_all = sum(r["length_m"] for r in rs) / 1000
        big = [(r, c) for r in rs for c in r["changes"] if c["magnitude_m"] >= 0.025 - 1e-9]
        samp = [(r, c) for r, c in big if c["samplable"]]
        found = sum(c["found"] for _, c in samp)
        two = [(r, c) for r, c in samp if c.get("two_lines")]
        small = [
            (r, c)
            for r in rs
            for c in r["changes"]
            if c["truth_kind"] == "displaced" and c["magnitude_m"] < 0.025 - 1e-9
        ]
        found_two = sum(c["found"] for _, c in two)
        out[geometry] = {
            "runs": len(rs),
            "unchanged_runs": len(unchanged),
            "unchanged_km": km_u,
            "false_alarms_unchanged": fa_u,
            "false_alarms_per_km_unchanged": fa_u / km_u if km_u else None,
            "false_alarms_per_km_unchanged_95": poisson_rate(fa_u, km_u) if km_u else None,
            "false_alarms_all": fa_all,
            "km_all": km_all,
            "false_alarms_per_km_all": fa_all / km_all if km_all else None,
            "false_alarms_per_km_all_95": poisson_rate(fa_all, km_all) if km_all else None,
            "samplable_changes": len(samp),
            "samplable_found": found,
            "recall_samplable": found / len(samp) if samp else None,
            "recall_samplable_95": wilson(found, len(samp)),
            "small_moves": len(small),
            "small_moves_samplable": sum(bool(c["samplable"]) for _, c in small),
            "small_moves_found": sum(c["found"] for _, c in small),
            "small_moves_samplable_found": sum(c["found"] for _, c in small if c["samplable"]),
            "two_line_changes": len(two),
            "two_line_found": found_two,
            "recall_two_lines_95": wilson(found_two, len(two)),
            "all_changes": len(big),
            "all_found": sum(c["found"] for _, c in big),
            "missed": [
                f"seed {r['seed']} {c['object']} ({c['truth_kind']}, "
                f"{1000 * c['magnitude_m']:.0f} mm, x {1000 * c['move_x_m']:+.0f} mm, "
                f"lines {1000 * r['line_spacing_m']:.0f} mm)"
                for r, c in samp
                if not c["found"]
            ],
            "false_alarms_on": [
                f"seed {r['seed']} {fa['kind']} on {fa['on_part']}"
                for r in rs
                for fa in r["score"]["false_alarms"]
            ],
            "by_family": {
                fam: _family_line([r for r in rs if r["family"] == fam])
                for fam in sorted({r["family"] for r in rs})
            },
            "axis_error_mm_median": float(
                np.median([r["axis_error_mm"] for r in rs if r["axis_error_mm"] is not None])
            ),
            "axis_error_mm_max": float(
                np.max([r["axis_error_mm"] for r in rs if r["axis_error_mm"] is not None])
            ),
            "unconfirmed": sum(r["unconfirmed"] for r in rs),
            "compare_s_median": float(np.median([r["compare_s"] for r in rs])),
        }
    return out


def _family_line(rs: list[dict]) -> dict[str, Any]:
    samp = [c for r in rs for c in r["changes"] if c["samplable"] and c["magnitude_m"] >= 0.025]
    return {
        "runs": len(rs),
        "km": sum(r["length_m"] for r in rs) / 1000,
        "false_alarms": sum(r["score"]["n_false_alarms"] for r in rs),
        "samplable": len(samp),
        "found": sum(c["found"] for c in samp),
    }


def markdown(summary: dict[str, Any], seeds: str) -> str:
    rows = []
    for geometry, s in summary.items():
        lo, hi = s["false_alarms_per_km_unchanged_95"] or (math.nan, math.nan)
        alo, ahi = s["false_alarms_per_km_all_95"] or (math.nan, math.nan)
        rlo, rhi = s["recall_samplable_95"]
        rows.append(
            [
                geometry,
                f"{s['runs']} ({s['unchanged_runs']} unchanged)",
                "-"
                if not s["unchanged_km"]
                else f"{s['false_alarms_unchanged']} in {s['unchanged_km']:.2f} km: "
                f"{s['false_alarms_per_km_unchanged']:.2f}/km [{lo:.2f}, {hi:.2f}]",
                f"{s['false_alarms_all']} in {s['km_all']:.2f} km: "
                f"{fmt(s['false_alarms_per_km_all'], 2)}/km [{alo:.2f}, {ahi:.2f}]",
                "-"
                if not s["samplable_changes"]
                else f"{s['samplable_found']} / {s['samplable_changes']} "
                f"({100 * (s['recall_samplable'] or 0):.1f} %) [{100 * rlo:.1f}, {100 * rhi:.1f}]",
                f"{s['two_line_found']} / {s['two_line_changes']}",
                f"{s['all_found']} / {s['all_changes']}",
                f"{s['axis_error_mm_median']:.2f} ({s['axis_error_mm_max']:.2f})",
            ]
        )
    header = [
        "geometry",
        "runs",
        "FA unchanged runs [95 %]",
        "FA all runs [95 %]",
        ">= 25 mm samplable found [95 %]",
        "of them on >= 2 lines",
        "all >= 25 mm found",
        "axis error mm, median (max)",
    ]
    lines = [f"## Scene families ({seeds})", "", markdown_table(header, rows), ""]
    for geometry, s in summary.items():
        fams = ", ".join(
            f"{f}: {v['runs']} runs, {v['km']:.2f} km, {v['false_alarms']} FA, "
            f"{v['found']}/{v['samplable']} found"
            for f, v in s["by_family"].items()
        )
        lines.append(f"- {geometry}: {fams}; unconfirmed single-line changes {s['unconfirmed']}")
        if s["small_moves"]:
            lines.append(
                f"  - moves under 25 mm: {s['small_moves_samplable_found']} / "
                f"{s['small_moves_samplable']} samplable found ({s['small_moves_found']} / "
                f"{s['small_moves']} in all)"
            )
        if s["missed"]:
            lines.append(f"  - missed ({len(s['missed'])}): " + "; ".join(s["missed"]))
        if s["false_alarms_on"]:
            lines.append(
                f"  - false anomalies ({len(s['false_alarms_on'])}): "
                + "; ".join(s["false_alarms_on"])
            )
    return "\n".join(lines)


SETS = {
    # name: (first seed, runs (full, quick), changed, move_m)
    "unchanged": (EVALUATION_SEED_START, (60, 4), False, (0.025, 0.06)),
    "changed": (EVALUATION_SEED_START + 100_000, (60, 4), True, (0.025, 0.06)),
    "moves 10 mm": (EVALUATION_SEED_START + 200_000, (20, 2), True, (0.01, 0.01)),
}
"""Evaluation sets: unchanged runs for false alarms (at least 1 km in all), changed runs with
changes of 25 mm or more for recall, and changed runs whose moves are 10 mm (the stretch)."""


def run(
    quick: bool = False,
    tuning: bool = False,
    n: int | None = None,
    geometry: str = "both",
) -> dict:
    """The evaluation sets (or, with ``tuning``, tuning seeds from 0, mixed as drawn)."""
    modes = ("given", "estimated") if geometry == "both" else (geometry,)
    plan: list[tuple[str, int, bool | None, tuple[float, float]]] = []
    if tuning:
        plan = [("tuning", s, None, (0.025, 0.06)) for s in range(n if n is not None else 40)]
    else:
        for name, (start, counts, changed, move) in SETS.items():
            count = n if n is not None else counts[1 if quick else 0]
            plan += [(name, start + i, changed, move) for i in range(count)]
    records = []
    t0 = time.perf_counter()
    for i, (label, seed, changed, move) in enumerate(plan):
        for mode in modes:
            rec = run_one(seed, mode, changed=changed, move_m=move, label=label)
            records.append(rec)
            s = rec["score"]
            fas = ", ".join(fa["on_part"] for fa in s["false_alarms"]) or "-"
            found = "".join(
                "F" if c["found"] else ("m" if c["samplable"] else "-") for c in rec["changes"]
            )
            print(
                f"[families {i + 1}/{len(plan)}] {label} seed {seed} {mode:9s} "
                f"{rec['description']}: changes [{found}] FA {s['n_false_alarms']} ({fas}) "
                f"axis err {rec['axis_error_mm']:.1f} mm, {rec['compare_s']:.1f} s",
                flush=True,
            )
    summary = {
        label: summarise([r for r in records if r["set"] == label])
        for label in dict.fromkeys(r["set"] for r in records)
    }
    fingerprint = core_fingerprint()
    text = "\n\n".join(markdown(summ, label) for label, summ in summary.items())
    return {
        "benchmark": "families",
        "tuning": tuning,
        "wall_s": time.perf_counter() - t0,
        "core_fingerprint": fingerprint,
        "summary": summary,
        "runs": records,
        "markdown": text + f"\n\n(core fingerprint {fingerprint})",
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a few seeds of each set")
    parser.add_argument("--tuning", action="store_true", help="tuning seeds (0...), not evaluation")
    parser.add_argument("--seeds", type=int, help="number of seeds (of each set)")
    parser.add_argument("--geometry", choices=("both", "given", "estimated"), default="both")
    parser.add_argument("--out", type=__import__("pathlib").Path)
    args = parser.parse_args()
    emit(run(args.quick, args.tuning, args.seeds, args.geometry), args.out)


if __name__ == "__main__":
    main()
