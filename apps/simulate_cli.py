"""``tubewatch simulate``: options to :class:`~tubewatch.simulate.SimulationParams`, files out.

A change is written ``move:NAME:DX,DY,DZ``, ``remove:NAME`` or ``add:NAME:X,Y,Z:SX,SY,SZ``
(an object of size SX x SY x SZ metres centred at X, Y, Z in the scene).
"""

from __future__ import annotations

import argparse
import json
import sys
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


def add_simulate_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scene", choices=["corridor", "tube"], default="corridor")
    p.add_argument("--length", type=float, default=None, help="scene length, m (15 / 24)")
    p.add_argument("--rate", type=float, default=20.0, help="rotation rate, Hz (20 or 40)")
    p.add_argument("--fov", type=float, default=None, help="field of view, deg (180; tube 360)")
    p.add_argument("--noise", type=float, default=0.010, help="range noise sigma, m")
    p.add_argument("--speed", type=float, default=0.3, help="mover speed of both runs, m/s")
    p.add_argument("--comparison-speed", type=float, default=None, help="m/s, default --speed")
    p.add_argument("--scale-error", type=float, default=0.002, help="encoder scale error")
    p.add_argument("--start-offset", type=float, default=0.03, help="start offset, m")
    p.add_argument("--yaw-error", type=float, default=0.3, help="mount yaw error, degrees")
    p.add_argument("--chainage", type=float, default=0.0, help="tube chainage of the scene start")
    p.add_argument(
        "--change",
        action="append",
        default=[],
        metavar="SPEC",
        help="move:NAME:DX,DY,DZ | remove:NAME | add:NAME:X,Y,Z:SX,SY,SZ (repeatable)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--quiet", action="store_true")


def params_from_args(args: argparse.Namespace) -> SimulationParams:
    scene_kw: dict[str, Any] = {"kind": args.scene, "chainage_m": args.chainage}
    if args.length is not None:
        scene_kw["length_m"] = args.length
    fov = args.fov if args.fov is not None else (360.0 if args.scene == "tube" else 180.0)
    sensor = SensorParams(rotation_hz=args.rate, fov_deg=fov, range_noise_m=args.noise)
    cmp_speed = args.comparison_speed or args.speed
    return SimulationParams(
        scene=SceneParams(**scene_kw),
        sensor=sensor,
        reference_mover=MoverParams(speed_mps=args.speed),
        comparison_mover=MoverParams(
            speed_mps=cmp_speed,
            encoder_scale_error=args.scale_error,
            start_offset_m=args.start_offset,
            mount_yaw_error_deg=args.yaw_error,
        ),
        changes=tuple(parse_change(c) for c in args.change),
        seed=args.seed,
    )


def run_simulate_command(args: argparse.Namespace) -> int:
    from apps.cli import progress_bar
    from tubewatch.io import write_point_cloud
    from tubewatch.simulate import write_pair

    try:
        params = params_from_args(args)
    except ValueError as exc:
        print(f"tubewatch simulate: {exc}", file=sys.stderr)
        return 2
    with progress_bar("simulate", not args.quiet) as on_progress:
        try:
            pair = simulate_pair(params, on_progress=on_progress)
        except ValueError as exc:
            print(f"tubewatch simulate: {exc}", file=sys.stderr)
            return 2
    files = write_pair(pair, Path(args.out), lambda p, c: write_point_cloud(p, c))
    print(
        json.dumps(
            {
                "reference": str(files.reference),
                "comparison": str(files.comparison),
                "truth": str(files.truth),
                "points": pair.truth["n_points"],
                "changes": [f"{c['kind']} {c['object']}" for c in pair.truth["changes"]],
            },
            indent=1,
        )
    )
    return 0
