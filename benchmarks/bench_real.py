"""Registration of a real LiDAR scan pair that no one on this project wrote (../shared/data).

``real-registration/``: source.ply into target.ply, with the given pose T_target_source (an
estimate, within about 2 cm and 0.2 degrees of another project's).
``tubewatch.compare.register.register`` runs from the identity and from noisy starting guesses
around the given pose (each 0.5 m away in a random direction and turned 3 degrees about a
random axis); the error of each result against
the given pose is reported. Goal: within 5 cm and 0.5 degrees.

The shared folder is ``$TUBEWATCH_SHARED_DIR`` or ``shared`` beside the checkout.

Run: ``python -m benchmarks.bench_real [--quick] [--out results.json]``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from benchmarks.evaluate import emit, fmt, markdown_table, pose_error
from tubewatch.compare.register import OUTDOOR_SCAN_PARAMS, register
from tubewatch.io import read_point_cloud

ROOT = Path(__file__).resolve().parents[1]
PARAMS = OUTDOOR_SCAN_PARAMS
N_GUESSES = 8
GUESS_TRANSLATION_M = 0.5
GUESS_ROTATION_DEG = 3.0
GOAL_TRANSLATION_M = 0.05
GOAL_ROTATION_DEG = 0.5


def data_dir() -> Path:
    shared = Path(os.environ.get("TUBEWATCH_SHARED_DIR", ROOT.parent / "shared"))
    return shared / "data" / "real-registration"


def guesses(T_true: NDArray[np.float64], n: int, seed: int = 0) -> list[NDArray[np.float64]]:
    """n starting poses around T_true (4, 4): each offset by GUESS_TRANSLATION_M in a random
    direction and turned by GUESS_ROTATION_DEG about a random axis."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        d, axis = rng.normal(size=3), rng.normal(size=3)
        E = np.eye(4)
        E[:3, :3] = Rotation.from_rotvec(
            np.radians(GUESS_ROTATION_DEG) * axis / np.linalg.norm(axis)
        ).as_matrix()
        E[:3, 3] = GUESS_TRANSLATION_M * d / np.linalg.norm(d)
        out.append(T_true @ E)
    return out


def run(quick: bool = False) -> dict[str, Any]:
    """Register from the identity and the noisy guesses; errors against the given pose."""
    folder = data_dir()
    if not folder.is_dir():
        return {
            "benchmark": "real",
            "skipped": f"no real-registration data (set TUBEWATCH_SHARED_DIR): {folder.name}",
            "markdown": "## Real scan pair\n\nskipped: the shared real-registration data is absent",
        }
    target = read_point_cloud(folder / "target.ply")
    source = read_point_cloud(folder / "source.ply")
    T_true = np.loadtxt(folder / "T_target_source.txt").reshape(4, 4)
    starts = [("identity", np.eye(4))] + [
        (f"guess {k}", T) for k, T in enumerate(guesses(T_true, 2 if quick else N_GUESSES))
    ]
    rows = []
    for name, T_init in starts:
        t0 = time.perf_counter()
        res = register(target, source, PARAMS, T_init=T_init)
        elapsed = time.perf_counter() - t0
        t_err, r_err = pose_error(res.T_reference_comparison, T_true)
        t0_err, r0_err = pose_error(T_init, T_true)
        row = {
            "start": name,
            "start_translation_error_m": t0_err,
            "start_rotation_error_deg": r0_err,
            "translation_error_m": t_err,
            "rotation_error_deg": r_err,
            "within_goal": t_err <= GOAL_TRANSLATION_M and r_err <= GOAL_ROTATION_DEG,
            "converged": res.converged,
            "iterations": res.iterations,
            "degenerate_axes": list(res.degenerate_axes),
            "rmse_m": res.rmse_m,
            "register_s": elapsed,
        }
        rows.append(row)
        print(
            f"[real] {name}: {100 * t_err:.1f} cm, {r_err:.3f} deg "
            f"({'ok' if row['within_goal'] else 'OUTSIDE goal'}), {elapsed:.2f} s",
            flush=True,
        )
    n_ok = sum(r["within_goal"] for r in rows)
    table = markdown_table(
        ["start", "start error cm / deg", "error cm", "error deg", "goal", "iters", "s"],
        [
            [
                r["start"],
                f"{100 * r['start_translation_error_m']:.0f} / {r['start_rotation_error_deg']:.2f}",
                fmt(100 * r["translation_error_m"], 2),
                fmt(r["rotation_error_deg"], 3),
                "ok" if r["within_goal"] else "**outside**",
                r["iterations"],
                fmt(r["register_s"], 2),
            ]
            for r in rows
        ],
    )
    text = "\n".join(
        [
            "## Real scan pair (small_gicp's test data): register(target, source)",
            "",
            f"{len(target)} target and {len(source)} source points; goal within "
            f"{100 * GOAL_TRANSLATION_M:g} cm and {GOAL_ROTATION_DEG:g} deg of the given pose: "
            f"**{n_ok} / {len(rows)}** starts. Median time "
            f"{statistics.median(r['register_s'] for r in rows):.2f} s.",
            "",
            table,
        ]
    )
    return {
        "benchmark": "real",
        "quick": quick,
        "params": PARAMS.model_dump(mode="json"),
        "n_points": [len(target), len(source)],
        "starts": rows,
        "within_goal": n_ok,
        "register_s_median": statistics.median(r["register_s"] for r in rows),
        "markdown": text,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="two guesses only")
    parser.add_argument("--out", type=Path, help="write the JSON results here")
    args = parser.parse_args()
    emit(run(quick=args.quick), args.out)


if __name__ == "__main__":
    main()
