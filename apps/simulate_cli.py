"""``tubewatch simulate``: options to :class:`~tubewatch.simulate.SimulationParams`, files out.

A change is written ``move:NAME:DX,DY,DZ``, ``remove:NAME`` or ``add:NAME:X,Y,Z:SX,SY,SZ``
(an object of size SX x SY x SZ metres centred at X, Y, Z in the scene).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from tubewatch.simulate import (
    Change,
    MoverParams,
    Part,
    SceneParams,
    SensorParams,
    SimulationParams,
    simulate_pair,
)


def parse_change(text: str) -> Change:
    """One change from its command-line spelling (see module doc); ValueError names the fault."""
    parts = text.split(":")

    def vec(s: str, what: str) -> tuple[float, float, float]:
        values = [float(v) for v in s.split(",")]
        if len(values) != 3:
            raise ValueError(f"change {text!r}: {what} needs three numbers, got {s!r}")
        return (values[0], values[1], values[2])

    kind = parts[0]
    if kind == "move" and len(parts) == 3:
        return Change(kind="move", target=parts[1], displacement_m=vec(parts[2], "displacement"))
    if kind == "remove" and len(parts) == 2:
        return Change(kind="remove", target=parts[1])
    if kind == "add" and len(parts) == 4:
        part = Part(
            name=parts[1],
            category="object",
            centre_m=vec(parts[2], "centre"),
            size_m=vec(parts[3], "size"),
        )
        return Change(kind="add", part=part)
    raise ValueError(
        f"change {text!r}: expected move:NAME:DX,DY,DZ, remove:NAME or add:NAME:X,Y,Z:SX,SY,SZ"
    )


SCENES = ("corridor", "tube")


def add_scene_arguments(p: argparse.ArgumentParser | argparse._ArgumentGroup) -> None:
    """The simulator options ``simulate`` and ``mover --simulate`` share, under one spelling
    (the mover's older spellings stay as aliases)."""
    p.add_argument("--scene", choices=SCENES, default="corridor", help="what is simulated")
    p.add_argument(
        "--length",
        "--length-m",
        dest="length_m",
        metavar="M",
        type=float,
        default=None,
        help="scene length, m (default: corridor 15, tube 24)",
    )
    p.add_argument(
        "--rate",
        "--rotation-hz",
        dest="rotation_hz",
        metavar="HZ",
        type=float,
        default=20.0,
        help="scanner rotation rate, Hz (20 or 40)",
    )
    p.add_argument(
        "--chainage",
        "--chainage-m",
        dest="chainage_m",
        metavar="M",
        type=float,
        default=0.0,
        help="tube chainage of the scene's start, m",
    )
    p.add_argument(
        "--mover-speed",
        "--mover-speed-mps",
        dest="mover_speed_mps",
        metavar="M/S",
        type=float,
        default=0.3,
        help="mover speed, m/s",
    )
    p.add_argument("--seed", type=int, default=0, help="random seed")


def add_simulate_arguments(p: argparse.ArgumentParser) -> None:
    from apps.conventions import add_json_options

    add_scene_arguments(p)
    p.add_argument(
        "--speed", dest="mover_speed_mps", type=float, help=argparse.SUPPRESS
    )  # the old spelling of --mover-speed
    p.add_argument("--fov", type=float, default=None, help="field of view, deg (180; tube 360)")
    p.add_argument("--noise", type=float, default=0.010, help="range noise sigma, m")
    p.add_argument(
        "--comparison-speed", type=float, default=None, help="m/s (default: --mover-speed)"
    )
    p.add_argument("--scale-error", type=float, default=0.002, help="encoder scale error")
    p.add_argument("--start-offset", type=float, default=0.03, help="start offset, m")
    p.add_argument("--yaw-error", type=float, default=0.3, help="mount yaw error, degrees")
    p.add_argument(
        "--change",
        action="append",
        default=[],
        metavar="SPEC",
        help="move:NAME:DX,DY,DZ | remove:NAME | add:NAME:X,Y,Z:SX,SY,SZ (repeatable); "
        "an unknown NAME is refused with the scene's part names",
    )
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_json_options(p)


def params_from_args(args: argparse.Namespace) -> SimulationParams:
    scene_kw: dict[str, Any] = {"kind": args.scene, "chainage_m": args.chainage_m}
    if args.length_m is not None:
        scene_kw["length_m"] = args.length_m
    fov = args.fov if args.fov is not None else (360.0 if args.scene == "tube" else 180.0)
    sensor = SensorParams(rotation_hz=args.rotation_hz, fov_deg=fov, range_noise_m=args.noise)
    cmp_speed = args.comparison_speed or args.mover_speed_mps
    scene = SceneParams(**scene_kw)
    changes = tuple(parse_change(c) for c in args.change)
    check_change_targets(scene, changes)
    return SimulationParams(
        scene=scene,
        sensor=sensor,
        reference_mover=MoverParams(speed_mps=args.mover_speed_mps),
        comparison_mover=MoverParams(
            speed_mps=cmp_speed,
            encoder_scale_error=args.scale_error,
            start_offset_m=args.start_offset,
            mount_yaw_error_deg=args.yaw_error,
        ),
        changes=changes,
        seed=args.seed,
    )


def check_change_targets(scene: SceneParams, changes: tuple[Change, ...]) -> None:
    """Refuse a move or remove of a part the scene does not have, naming the parts it has."""
    from tubewatch.simulate import scene_parts

    names = [p.name for p in scene_parts(scene)]
    for change in changes:
        if change.target is not None and change.target not in names:
            raise ValueError(
                f"the {scene.kind} scene has no part {change.target!r}; its parts: "
                + ", ".join(names)
            )


def run_simulate_command(args: argparse.Namespace) -> int:
    from apps.conventions import Exit, emit_json, fail, json_targets, progress_bar
    from tubewatch.io import write_point_cloud
    from tubewatch.simulate import write_pair

    try:
        params = params_from_args(args)
    except ValueError as exc:
        return fail("simulate", str(exc), Exit.USAGE)
    with progress_bar("simulate", not args.quiet) as on_progress:
        try:
            pair = simulate_pair(params, on_progress=on_progress)
        except ValueError as exc:
            return fail("simulate", str(exc), Exit.USAGE)
    files = write_pair(pair, Path(args.out), lambda p, c: write_point_cloud(p, c))
    summary = {
        "reference": str(files.reference),
        "comparison": str(files.comparison),
        "truth": str(files.truth),
        "points": pair.truth["n_points"],
        "changes": [f"{c['kind']} {c['object']}" for c in pair.truth["changes"]],
    }
    targets = json_targets(args)
    if "-" not in targets:
        print(
            f"simulated {summary['points']} points: {summary['reference']}, "
            f"{summary['comparison']}, truth {summary['truth']}"
        )
        for change in summary["changes"]:
            print(f"  change: {change}")
    emit_json(summary, targets)
    return Exit.OK
