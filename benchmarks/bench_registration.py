"""Registration along x against the simulator's truth, on randomised scene families.

Per run (``random_scenario(seed)``): the comparison is registered to the reference as the
pipeline does (encoder prior, robust ICP, along-track fit), and every 20th comparison point is
mapped by the estimate and by the true affine map of the simulation. Reported: the median and
95th percentile of the error along x, the share of points whose error exceeds the x bound the
registration itself reports (detection trusts that bound: a point beyond it is where a false
anomaly can start), the largest error as a share of the bound (how much margin a narrower
bound would spend), and how many fixtures the along-track fit used.

Tuning seeds by default (this is a diagnostic of the method's own parts); ``--evaluation``
draws evaluation seeds, which must never be used to choose between variants.

Run: ``python -m benchmarks.bench_registration [--seeds N] [--evaluation] [--out FILE]``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.evaluate import core_fingerprint
from tubewatch.compare.register import register
from tubewatch.compare.register.icp import apply_transform
from tubewatch.simulate import simulate_pair
from tubewatch.simulate.families import EVALUATION_SEED_START, random_scenario


def run_one(seed: int) -> dict[str, Any]:
    scn = random_scenario(seed)
    pair = simulate_pair(scn.params)
    reg = register(pair.reference, pair.comparison)
    P = pair.comparison.points[::20].astype(np.float64)
    true = np.asarray(pair.truth["A_reference_comparison_true"], dtype=np.float64)
    moved = apply_transform(reg.T_reference_comparison, P)
    err_x = moved[:, 0] - apply_transform(true, P)[:, 0]
    bound = reg.x_bound_at(moved)
    fit = reg.along_track
    return {
        "seed": seed,
        "family": scn.family,
        "line_spacing_m": scn.line_spacing_m,
        "x_error_median_m": float(np.median(err_x)),
        "x_error_p95_abs_m": float(np.percentile(np.abs(err_x), 95)),
        "x_bound_median_m": float(np.nanmedian(bound)),
        "beyond_bound_share": float(np.mean(np.abs(err_x) > bound)),
        # How close the run came to its bound: the margin a narrower bound would spend.
        "x_error_over_bound_max": float(np.nanmax(np.abs(err_x) / bound)),
        "fixed": bool(fit is not None and fit.fixed),
        "fixtures": 0 if fit is None else fit.n_measurements,
        "agreeing": 0 if fit is None else fit.n_inliers,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=40)
    parser.add_argument("--evaluation", action="store_true", help="evaluation seeds")
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    start = EVALUATION_SEED_START if args.evaluation else 0
    records = []
    for i, seed in enumerate(range(start, start + args.seeds)):
        r = run_one(seed)
        records.append(r)
        print(
            f"[registration {i + 1}/{args.seeds}] seed {seed} {r['family']:8s} lines "
            f"{r['line_spacing_m'] * 1000:5.1f} mm: x error median "
            f"{r['x_error_median_m'] * 1000:+6.1f} mm, p95 {r['x_error_p95_abs_m'] * 1000:5.1f} "
            f"mm, bound {r['x_bound_median_m'] * 1000:5.1f} mm, beyond it "
            f"{r['beyond_bound_share']:.1%} (largest error {r['x_error_over_bound_max']:.2f} of "
            f"it); fixtures {r['agreeing']}/{r['fixtures']}"
            f"{'' if r['fixed'] else ' (x kept the encoder)'}",
            flush=True,
        )
    beyond = [r for r in records if r["beyond_bound_share"] > 0]
    print(
        f"runs with points beyond their x bound: {len(beyond)} of {len(records)}"
        + "".join(f"; seed {r['seed']} {r['beyond_bound_share']:.1%}" for r in beyond)
    )
    ratios = sorted(r["x_error_over_bound_max"] for r in records if r["fixed"])
    if ratios:
        print(
            f"largest |x error| over the bound, runs whose fit fixed x ({len(ratios)}): median "
            f"{np.median(ratios):.2f}, 90th percentile {np.percentile(ratios, 90):.2f}, max "
            f"{ratios[-1]:.2f}"
        )
    print(f"(core fingerprint {core_fingerprint()})")
    if args.out:
        args.out.write_text(json.dumps({"records": records}, indent=2) + "\n")


if __name__ == "__main__":
    main()
