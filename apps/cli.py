"""The ``tubewatch`` command line.

Core commands (simulate, info, compare, demo) run here; service commands (serve, token, worker,
migrate) are handed to ``backend.cli`` and the mover client to ``apps.mover``, imported only
when used so the core commands start fast.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from apps.conventions import (
    EXIT_CODES_HELP,
    Exit,
    HelpFormatter,
    add_json_options,
    emit_json,
    fail,
    json_targets,
    progress_bar,
    version_text,
)

if TYPE_CHECKING:  # imported where used, so the commands start fast
    from tubewatch.compare.pipeline import ComparisonResult, PipelineParams
    from tubewatch.scan.geometry import ScannerGeometry

__all__ = ["build_parser", "format_summary", "main", "progress_bar"]

SERVICE_COMMANDS = {"serve", "token", "worker", "migrate"}


def _cmd_info(args: argparse.Namespace) -> int:
    from tubewatch.io import PointCloudFormatError, describe

    try:
        info = describe(Path(args.file), format=args.format)
    except (PointCloudFormatError, OSError) as exc:
        return fail("info", f"{args.file}: {exc}", Exit.BAD_INPUT)
    targets = json_targets(args)
    if "-" not in targets:
        print(str(info))
    emit_json(info.to_dict(), targets)
    return Exit.OK


def _pipeline_params(args: argparse.Namespace) -> PipelineParams:
    from tubewatch.compare.pipeline import PipelineParams
    from tubewatch.compare.tube import EnvelopeParams

    params = PipelineParams().with_threshold(args.threshold)
    det = params.detection
    tube = params.tube
    if args.envelope is not None:
        cy, cz, r = args.envelope
        tube = tube.model_copy(
            update={"envelope": EnvelopeParams(centre_yz_m=(cy, cz), radius_m=r)}
        )
    return params.model_copy(update={"detection": det, "tube": tube})


def _mover_geometry(path: str) -> ScannerGeometry:
    """The scanner geometry in a mover file: ``{"sensor": {...}}`` or the sensor object."""
    from pydantic import ValidationError

    from tubewatch.scan.geometry import ScannerGeometry, SensorSpec

    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise ValueError(f"mover file {path}: {exc}") from None
    if isinstance(data, dict) and "sensor" in data:
        data = data["sensor"]
    try:
        return ScannerGeometry.from_spec(SensorSpec.model_validate(data))
    except ValidationError as exc:
        problems = "; ".join(
            f"{'.'.join(str(p) for p in e['loc']) or 'sensor'}: {e['msg']}" for e in exc.errors()
        )
        raise ValueError(f"mover file {path}: {problems}") from None


def _geometries(
    args: argparse.Namespace,
) -> tuple[ScannerGeometry | None, ScannerGeometry | None]:
    """(reference, comparison) ScannerGeometry from the command line; None: not stated."""
    from tubewatch.scan.geometry import ScannerGeometry, SensorSpec

    both = None
    if args.sensor_axis is not None:
        both = ScannerGeometry.from_spec(SensorSpec(axis_yz_m=tuple(args.sensor_axis)))
    if args.mover:
        both = _mover_geometry(args.mover)
    ref = _mover_geometry(args.reference_mover) if args.reference_mover else both
    cmp = _mover_geometry(args.comparison_mover) if args.comparison_mover else both
    return ref, cmp


def _cmd_compare(args: argparse.Namespace) -> int:
    from pydantic import ValidationError

    from tubewatch.compare.pipeline import compare
    from tubewatch.io import PointCloudFormatError, read_point_cloud

    for out in (args.las, args.ply):
        suffixes = (".las", ".laz") if out is args.las else (".ply",)
        if out and Path(out).suffix.lower() not in suffixes:
            return fail(
                "compare", f"{out}: the name must end in {' or '.join(suffixes)}", Exit.USAGE
            )
    try:
        reference = read_point_cloud(Path(args.reference), format=args.format)
        comparison = read_point_cloud(Path(args.comparison), format=args.format)
    except (PointCloudFormatError, OSError) as exc:
        return fail("compare", str(exc), Exit.BAD_INPUT)
    try:
        ref_geom, cmp_geom = _geometries(args)
    except (ValueError, ValidationError) as exc:
        return fail("compare", str(exc), Exit.BAD_INPUT)
    params = _pipeline_params(args)
    with progress_bar("compare", not args.quiet) as on_progress:
        result = compare(
            reference,
            comparison,
            params,
            reference_geometry=ref_geom,
            comparison_geometry=cmp_geom,
            on_progress=on_progress,
        )
    targets = json_targets(args)
    emit_json(result.to_json_dict(), targets)
    if args.png:
        from apps.report import render_comparison_png

        render_comparison_png(result, Path(args.png))
    for out in (args.las, args.ply):
        if out:
            from tubewatch.io.export import write_comparison

            write_comparison(
                out,
                result.viewer_artefact(float(result.reference_origin[0])),
                {a.id: a.kind for a in result.anomalies},
            )
    if not targets or args.verbose:
        # With JSON on stdout, the summary goes to stderr so stdout stays one JSON document.
        print(format_summary(result), file=sys.stderr if "-" in targets else sys.stdout)
    if args.fail_on_anomaly and result.anomalies:
        return Exit.ANOMALIES
    return Exit.OK


def format_summary(result: ComparisonResult) -> str:
    reg = result.registration
    t = reg.T_reference_comparison[:3, 3]
    lines = [
        f"registration: {reg.method}, converged={reg.converged}, {reg.iterations} iterations, "
        f"RMS on stable structure {reg.rmse_m * 1000:.1f} mm",
        f"  translation {t[0]:+.4f} {t[1]:+.4f} {t[2]:+.4f} m, along-track scale "
        f"{reg.scale_x * 1e3:+.3f} per mille, "
        f"degenerate axes: {', '.join(reg.degenerate_axes) or 'none'}",
        f"anomalies: {len(result.anomalies)} (threshold {result.params.threshold_m * 1000:.0f} mm)",
    ]
    for a in result.anomalies:
        size = [hi - lo for lo, hi in zip(a.bbox_min, a.bbox_max, strict=True)]
        lines.append(
            f"  #{a.id} {a.kind:<9} chainage {a.chainage_m:8.3f} m  y {a.centroid[1]:+.3f} z "
            f"{a.centroid[2]:+.3f}  size {size[0]:.2f}x{size[1]:.2f}x{size[2]:.2f} m  max dev "
            f"{a.max_deviation_m * 1000:.0f} mm  {a.n_points} pts  {a.severity}"
        )
    summ = result.tube.summary()
    d, w, h = (summ["diameter_m"]["mean"], summ["width_m"]["mean"], summ["height_m"]["mean"])
    section = summ["section"]
    if section == "rectangular":
        shape = "rectangular section " + (f"{w:.3f} m wide" if w else "(width not seen)")
        shape += f", {h:.3f} m high" if h else ""
    elif d:
        shape = f"circular section, mean diameter {d:.3f} m"
    else:
        shape = f"{section} section, no cross-section measures"
    gradient = summ["gradient_percent"]
    lines.append(
        f"tube: gradient {gradient:+.3f} %, {shape}" if gradient == gradient else f"tube: {shape}"
    )
    lines.append("timings: " + ", ".join(f"{k} {v:.2f} s" for k, v in result.timings_s.items()))
    return "\n".join(lines)


def _cmd_simulate(args: argparse.Namespace) -> int:
    from apps.simulate_cli import run_simulate_command

    return run_simulate_command(args)


def _cmd_demo(args: argparse.Namespace) -> int:
    from apps.demo import run_demo

    return run_demo(args)


def _formats() -> list[str]:
    from tubewatch.io import FORMATS

    return list(FORMATS)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="tubewatch",
        description=__doc__.splitlines()[0],
        epilog=EXIT_CODES_HELP,
        formatter_class=HelpFormatter,
    )
    parser.add_argument("--version", action="version", version=version_text())
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def command(name: str, help: str) -> argparse.ArgumentParser:
        return sub.add_parser(
            name, help=help, formatter_class=HelpFormatter, epilog=EXIT_CODES_HELP
        )

    p = command("info", "what a point-cloud file holds")
    p.add_argument("file")
    p.add_argument("--format", choices=_formats(), help="the file's format (default: its suffix)")
    add_json_options(p)
    p.set_defaults(func=_cmd_info)

    p = command("compare", "compare a comparison scan with its reference")
    p.add_argument("reference")
    p.add_argument("comparison")
    p.add_argument("--threshold", type=float, default=0.02, help="change threshold, metres")
    p.add_argument("--format", choices=_formats(), help="both files' format (default: suffix)")
    add_json_options(p, legacy_file=True)
    p.add_argument("--png", metavar="OUT", help="write a picture (Fig. 15 colours)")
    p.add_argument(
        "--las",
        metavar="OUT",
        help="write the aligned comparison and the reference as LAS 1.4 (.las or .laz) with "
        "extra dimensions deviation_m, label (0 unchanged, 1 appeared, 2 missing, 3 displaced), "
        "anomaly and source",
    )
    p.add_argument("--ply", metavar="OUT", help="the same as PLY with scalar fields")
    p.add_argument(
        "--fail-on-anomaly",
        action="store_true",
        help="exit with 1 when anomalies were found (for scripts and CI)",
    )
    p.add_argument(
        "--sensor-axis",
        type=float,
        nargs=2,
        metavar=("Y", "Z"),
        help="scanner axis (y, z) in the cross-section, metres, for both scans",
    )
    p.add_argument(
        "--mover",
        metavar="FILE.json",
        help='the scanner of both scans: {"sensor": {"axis_yz_m": [y, z], ...}}',
    )
    p.add_argument("--reference-mover", metavar="FILE.json", help="the reference's scanner")
    p.add_argument("--comparison-mover", metavar="FILE.json", help="the comparison's scanner")
    p.add_argument(
        "--envelope",
        type=float,
        nargs=3,
        metavar=("CY", "CZ", "R"),
        help="vehicle envelope circle in the cross-section, metres",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--verbose", action="store_true", help="print the summary with --json too")
    p.set_defaults(func=_cmd_compare)

    from apps.simulate_cli import add_simulate_arguments

    p = command("simulate", "simulate a reference and a comparison run")
    add_simulate_arguments(p)
    p.set_defaults(func=_cmd_simulate)

    p = command("demo", "the main job on the embedded default")
    p.add_argument("--out", default="demo-out", help="folder for the demo's files")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--core-only", action="store_true", help="no service: simulate and compare only")
    p.add_argument("--keep-running", action="store_true", help="leave the stack running")
    p.set_defaults(func=_cmd_demo)

    for name in sorted(SERVICE_COMMANDS) + ["mover", "viewer"]:
        sub.add_parser(
            name, help=f"service command (see `tubewatch {name} --help`)", add_help=False
        )
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args_list = list(sys.argv[1:] if argv is None else argv)
    if args_list and args_list[0] in SERVICE_COMMANDS:
        from backend.cli import main as backend_main

        return int(backend_main(args_list) or 0)
    if args_list and args_list[0] == "mover":
        from apps.mover import main_mover

        return int(main_mover(args_list[1:]) or 0)
    if args_list and args_list[0] == "viewer":
        from frontend.viewer import main as viewer_main

        return int(viewer_main(args_list[1:]) or 0)
    parser = build_parser()
    args = parser.parse_args(args_list)  # a usage error exits with 2 (argparse's own code)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    raise SystemExit(main())
