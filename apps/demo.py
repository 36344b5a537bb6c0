"""``make demo``: the main job on the embedded default.

Simulates a corridor segment before and after changes (a pillar moved 25 mm along the tube, a
bracket removed, a 10 cm object left on the floor), compares them with the pipeline, writes the
files and a Fig. 15-style picture, then (unless ``--core-only``) runs the whole stack: API,
worker, database and broker on the embedded default, through the HTTP API.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from tubewatch.simulate import Change, Part, SceneParams, SimulationParams

DEMO_CHANGES = (
    Change(kind="move", target="pillar_10", displacement_m=(0.025, 0.0, 0.0)),
    Change(kind="remove", target="bracket_L03"),
    Change(
        kind="add",
        part=Part(
            name="dropped_tool",
            category="object",
            centre_m=(11.8, 0.3, 0.05),
            size_m=(0.10, 0.08, 0.10),
        ),
    ),
)


def demo_params(seed: int = 7) -> SimulationParams:
    return SimulationParams(scene=SceneParams(kind="corridor"), changes=DEMO_CHANGES, seed=seed)


def run_demo(args: argparse.Namespace) -> int:
    from apps.cli import format_summary, progress_bar
    from apps.report import render_comparison_png
    from tubewatch.compare.pipeline import PipelineParams, compare
    from tubewatch.io import write_point_cloud
    from tubewatch.simulate import simulate_pair, write_pair

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with progress_bar("simulate corridor") as on_progress:
        pair = simulate_pair(demo_params(), on_progress=on_progress)
    files = write_pair(pair, out, lambda p, c: write_point_cloud(p, c))
    print(f"simulated {pair.truth['n_points']} points -> {files.reference}, {files.comparison}")
    print("truth: " + "; ".join(f"{c['kind']} {c['object']}" for c in pair.truth["changes"]))
    with progress_bar("compare") as on_progress:
        result = compare(pair.reference, pair.comparison, PipelineParams(), on_progress=on_progress)
    (out / "result.json").write_text(json.dumps(result.to_json_dict(), indent=1))
    png = render_comparison_png(result, out / "comparison.png")
    print(format_summary(result))
    print(f"picture: {png}\nresult: {out / 'result.json'}")
    if args.core_only:
        return 0
    try:
        from apps.demo_stack import run_demo as run_stack_demo
    except ImportError as exc:  # the service is not installed in this environment
        print(f"service demo unavailable: {exc}")
        return 1
    run_stack_demo(
        out / "data",
        port=args.port,
        keep_running=args.keep_running,
        reference=files.reference,
        comparison=files.comparison,
    )
    return 0
