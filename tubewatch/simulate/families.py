"""Randomised scenes and runs: scene families the method is not tuned on.

``random_scenario(seed, family)`` draws, deterministically from the seed, a tube segment, its
fixtures, a scanner and its mount, a mover and its errors, and (for changed runs) the changes:

* families: ``corridor`` (rectangular, 1.8-4 m wide, 2.2-4 m high), ``tube`` (circular, radius
  1.2-2.2 m) and ``horseshoe`` (flat floor, vertical walls, a semicircular arch);
* fixtures along the direction of travel (cable trays on walls and ceiling, pipes and cables on
  brackets' standoff, rails and a guideway on the floor) and across it (brackets, ribs, joints,
  frames), niches in walls, movable objects; some surfaces dark (no return);
* the scanner: axis 0.3-2.0 m above the floor and up to 0.6 m off the centreline, field of view
  180-360 degrees pointing anywhere, 10-50 Hz, range noise growing with range and incidence,
  beam divergence with mixed pixels at depth edges, dropped beams and rotations;
* the mover: 0.2-2 m/s; the comparison run's encoder scale and offset errors of either sign and
  its mount's yaw, pitch and roll up to 0.5 degrees;
* changes: objects that appear (3-20 cm), fixtures or objects that go missing, and moves of
  ``move_m`` (25-60 mm by default) along x, across, or along the wall.

Seeds below ``EVALUATION_SEED_START`` are tuning seeds; the benchmark reports on seeds from it
onwards only. ``HELD_OUT_FAMILIES`` are never drawn for tuning.
"""

from __future__ import annotations

import math
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel

from tubewatch.scan.assemble import MountParams
from tubewatch.simulate.mover import MoverParams
from tubewatch.simulate.pair import SimulationParams
from tubewatch.simulate.scenes import Change, Niche, Part, SceneParams
from tubewatch.simulate.sensor import SensorParams

Family = Literal["corridor", "tube", "horseshoe"]
FAMILIES: tuple[Family, ...] = ("corridor", "tube", "horseshoe")
TUNING_FAMILIES: tuple[Family, ...] = ("corridor", "tube")
HELD_OUT_FAMILIES: tuple[Family, ...] = ("horseshoe",)
EVALUATION_SEED_START = 1_000_000
ROTATION_RATES_HZ = (10.0, 12.0, 15.0, 20.0, 24.0, 25.0, 30.0, 40.0, 50.0)
"""Rates of 10-50 Hz with a whole number of 75 kHz pulses per turn."""


class ChangeInfo(BaseModel, frozen=True):
    """What a benchmark needs to know of one drawn change to judge whether it can be seen."""

    name: str
    kind: Literal["appeared", "missing", "displaced"]
    magnitude_m: float
    """The move's length, or the object's smallest extent for one that appeared or went."""
    size_x_m: float
    """The object's extent along x."""
    move_x_m: float = 0.0


class Scenario(BaseModel, frozen=True):
    """One drawn pair: the simulator's parameters and the drawn changes' summary."""

    family: Family
    seed: int
    params: SimulationParams
    changes: tuple[ChangeInfo, ...] = ()
    line_spacing_m: float
    description: str


class _Section:
    """Where the surfaces of a cross-section are: points and inward normals by position."""

    def __init__(self, family: Family, dims: dict[str, float]) -> None:
        self.family = family
        self.d = dims

    @property
    def width(self) -> float:
        return 2 * self.d["radius"] if self.family == "tube" else self.d["width"]

    @property
    def height(self) -> float:
        if self.family == "corridor":
            return self.d["height"]
        if self.family == "tube":
            return 2 * self.d["radius"]
        return self.d["spring"] + self.d["width"] / 2

    def wall_point(self, where: str, u: float) -> tuple[float, float, float, float]:
        """(y, z, n_y, n_z) on a surface: ``where`` floor | left | right | ceiling, ``u`` in
        [0, 1] along it (floor and ceiling from -y to +y, walls from bottom to top)."""
        if self.family == "tube":
            R = self.d["radius"]
            # angle from the bottom: floor about 0, walls about +-90, ceiling 180 degrees
            centre = {"floor": 0.0, "left": 90.0, "right": -90.0, "ceiling": 180.0}[where]
            phi = math.radians(centre + (u - 0.5) * 60.0)
            y, z = R * math.sin(phi), R - R * math.cos(phi)
            return y, z, -math.sin(phi), math.cos(phi)
        W = self.d["width"]
        if where == "floor":
            return (u - 0.5) * (W - 0.2), 0.0, 0.0, 1.0
        top = self.d["height"] if self.family == "corridor" else self.d["spring"]
        if where in ("left", "right"):
            sign = 1.0 if where == "left" else -1.0
            return sign * W / 2, 0.2 + u * (top - 0.4), -sign, 0.0
        if self.family == "corridor":
            return (u - 0.5) * (W - 0.2), top, 0.0, -1.0
        phi = math.radians(30.0 + u * 120.0)  # the arch, away from the spring line
        y, z = (W / 2) * math.cos(phi), top + (W / 2) * math.sin(phi)
        return y, z, -math.cos(phi), -math.sin(phi)


def _on_wall(
    name: str,
    sec: _Section,
    where: str,
    u: float,
    x: float,
    size: tuple[float, float, float],
    *,
    category: str,
    standoff: float = 0.0,
    reflectivity: float = 0.6,
) -> Part:
    """A box of size (along x, out of the wall, along the wall) against a surface."""
    y, z, ny, nz = sec.wall_point(where, u)
    sx, sd, sw = size
    embed = 0.03 if sec.family != "corridor" or where == "ceiling" else 0.0
    off = standoff + sd / 2 - embed
    roll = math.degrees(math.atan2(nz, ny)) - 90.0
    return Part(
        name=name,
        category=category,
        centre_m=(x, y + off * ny, z + off * nz),
        size_m=(sx, sd + embed, sw),
        rpy_deg=(roll, 0.0, 0.0),
        reflectivity=reflectivity,
    )


def _pipe(
    name: str, sec: _Section, where: str, u: float, L: float, diameter: float, standoff: float
) -> Part:
    y, z, ny, nz = sec.wall_point(where, u)
    off = standoff + diameter / 2
    return Part(
        name=name,
        category="fixture",
        shape="cylinder",
        centre_m=(L / 2, y + off * ny, z + off * nz),
        size_m=(L + 2.0, diameter, diameter),
        sides=16,
        reflectivity=0.5,
    )


def _fixtures(sec: _Section, L: float, rng: np.random.Generator) -> tuple[list[Part], list[Part]]:
    """(fixtures, movable objects) of a segment of length L."""
    fixtures: list[Part] = []
    objects: list[Part] = []
    surfaces = ("left", "right", "ceiling")
    # Along the direction of travel: trays (sometimes in sections), pipes, cables, rails.
    for k in range(int(rng.integers(0, 3))):
        where = str(rng.choice(surfaces))
        u = float(rng.uniform(0.25, 0.75))
        depth, thick = float(rng.uniform(0.15, 0.4)), float(rng.uniform(0.04, 0.1))
        if rng.random() < 0.5:
            fixtures.append(
                _on_wall(
                    f"tray_{k}", sec, where, u, L / 2, (L + 2.0, depth, thick), category="fixture"
                )
            )
        else:
            section = float(rng.uniform(0.8, 2.5))
            gap = float(rng.uniform(0.1, 0.6))
            x, j = float(rng.uniform(-0.5, 0.5)), 0
            while x < L + 0.5:
                fixtures.append(
                    _on_wall(
                        f"tray_{k}_{j}",
                        sec,
                        where,
                        u,
                        x + section / 2,
                        (section, depth, thick),
                        category="fixture",
                    )
                )
                x, j = x + section + gap, j + 1
    for k in range(int(rng.integers(0, 3))):
        where = str(rng.choice(surfaces))
        fixtures.append(
            _pipe(
                f"pipe_{k}",
                sec,
                where,
                float(rng.uniform(0.15, 0.85)),
                L,
                float(rng.uniform(0.04, 0.25)),
                float(rng.uniform(0.03, 0.15)),
            )
        )
    for k in range(int(rng.integers(0, 4))):
        where = str(rng.choice(surfaces))
        part = _pipe(
            f"cable_{k}",
            sec,
            where,
            float(rng.uniform(0.1, 0.9)),
            L,
            float(rng.uniform(0.012, 0.03)),
            float(rng.uniform(0.0, 0.05)),
        )
        dark = rng.random() < 0.4
        fixtures.append(part.model_copy(update={"reflectivity": 0.02 if dark else 0.4}))
    for k in range(int(rng.integers(0, 3))):
        u = float(rng.uniform(0.15, 0.85))
        fixtures.append(
            _on_wall(f"rail_{k}", sec, "floor", u, L / 2, (L + 2.0, 0.07, 0.15), category="fixture")
        )
    # Across it: brackets, ribs or frames, joints.
    if rng.random() < 0.8:
        spacing = float(rng.uniform(1.2, 4.0))
        size = (
            float(rng.uniform(0.04, 0.15)),
            float(rng.uniform(0.06, 0.2)),
            float(rng.uniform(0.1, 0.3)),
        )
        sides = [s for s in ("left", "right") if rng.random() < 0.8] or ["left"]
        u = float(rng.uniform(0.2, 0.8))
        x, k = float(rng.uniform(0.2, spacing)), 0
        while x < L - 0.1:
            for side in sides:
                fixtures.append(
                    _on_wall(
                        f"bracket_{side[0].upper()}{k:02d}",
                        sec,
                        side,
                        u,
                        x,
                        size,
                        category="fixture",
                        reflectivity=0.8,
                    )
                )
            x, k = x + spacing, k + 1
    if rng.random() < 0.5:
        spacing = float(rng.uniform(1.5, 5.0))
        width, depth = float(rng.uniform(0.05, 0.25)), float(rng.uniform(0.02, 0.12))
        joint = rng.random() < 0.3
        if joint:
            width, depth = float(rng.uniform(0.02, 0.05)), float(rng.uniform(0.01, 0.02))
        x, k = float(rng.uniform(0.3, spacing)), 0
        while x < L - 0.1:
            fixtures += _rib(f"{'joint' if joint else 'rib'}_{k:02d}", sec, x, width, depth)
            x, k = x + spacing, k + 1
    # Movable objects: boxes and cylinders on the floor, on walls, hanging.
    for k in range(int(rng.integers(0, 5))):
        objects.append(_random_object(f"object_{k}", sec, L, rng))
    return fixtures, objects


def _rib(name: str, sec: _Section, x: float, width: float, depth: float) -> list[Part]:
    """A rib or joint around the section: a ring in a tube, a frame (posts and lintel or arch)
    in a corridor or horseshoe tunnel."""
    if sec.family == "tube":
        R = sec.d["radius"]
        return [
            Part(
                name=name,
                category="fixture",
                shape="ring",
                centre_m=(x, 0.0, R),
                size_m=(width, 2 * R + 0.04, 2 * (R - depth)),
                sides=128,
            )
        ]
    W = sec.d["width"]
    top = sec.d["height"] if sec.family == "corridor" else sec.d["spring"]
    parts = [
        Part(
            name=f"{name}_{side}",
            category="fixture",
            centre_m=(x, sign * (W / 2 - depth / 2), top / 2),
            size_m=(width, depth, top),
        )
        for side, sign in (("left", 1.0), ("right", -1.0))
    ]
    if sec.family == "corridor":
        parts.append(
            Part(
                name=f"{name}_top",
                category="fixture",
                centre_m=(x, 0.0, top - depth / 2),
                size_m=(width, W, depth),
            )
        )
    else:
        parts.append(
            Part(
                name=f"{name}_arch",
                category="fixture",
                shape="ring",
                centre_m=(x, 0.0, top),
                size_m=(width, W + 0.04, W - 2 * depth),
                arc_deg=(0.0, 180.0),
                sides=128,
            )
        )
    return parts


def _random_object(name: str, sec: _Section, L: float, rng: np.random.Generator) -> Part:
    x = float(rng.uniform(1.0, L - 1.0))
    size = (
        float(rng.uniform(0.05, 0.3)),
        float(rng.uniform(0.05, 0.3)),
        float(rng.uniform(0.05, 0.5)),
    )
    where = str(rng.choice(("floor", "floor", "left", "right")))
    u = float(rng.uniform(0.15, 0.85))
    if where == "floor":
        return _on_wall(name, sec, "floor", u, x, (size[0], size[2], size[1]), category="object")
    return _on_wall(name, sec, where, u, x, size, category="object", reflectivity=0.7)


def _sensor(sec: _Section, rng: np.random.Generator) -> tuple[SensorParams, MountParams]:
    height = float(rng.uniform(0.3, min(2.0, sec.height - 0.3)))
    lateral = float(rng.uniform(-1, 1)) * min(0.6, sec.width / 2 - 0.35)
    fov = float(rng.choice((180.0, 240.0, 270.0, 300.0, 360.0)))
    # The field of view is centred on the sensor's +z; the mount's roll points it anywhere.
    roll = float(rng.uniform(0.0, 360.0))
    mount = MountParams(translation_m=(0.0, lateral, height), rpy_deg=(roll, 0.0, 0.0))
    divergent = rng.random() < 0.6
    sensor = SensorParams(
        rotation_hz=float(rng.choice(ROTATION_RATES_HZ)),
        fov_deg=fov,
        range_noise_m=float(rng.uniform(0.005, 0.015)),
        range_noise_per_m=float(rng.uniform(0.0, 0.003)),
        incidence_noise=float(rng.uniform(0.0, 0.3)),
        beam_divergence_mrad=float(rng.uniform(0.5, 3.0)) if divergent else 0.0,
        mixed_pixel_max_m=float(rng.uniform(0.3, 2.0)),
        dropout_fraction=float(rng.uniform(0.0, 0.02)),
        dropped_line_fraction=float(rng.uniform(0.0, 0.01)),
        dark_reflectivity=0.05,
        mount=mount,
    )
    return sensor, mount


def _movers(rng: np.random.Generator) -> tuple[MoverParams, MoverParams]:
    speed = float(rng.uniform(0.2, 2.0))
    ref = MoverParams(speed_mps=speed)
    cmp = MoverParams(
        speed_mps=speed * float(rng.uniform(0.8, 1.25)),
        encoder_scale_error=float(rng.uniform(-0.003, 0.003)),
        start_offset_m=float(rng.uniform(-0.05, 0.05)),
        mount_yaw_error_deg=float(rng.uniform(-0.5, 0.5)),
        mount_pitch_error_deg=float(rng.uniform(-0.5, 0.5)),
        mount_roll_error_deg=float(rng.uniform(-0.5, 0.5)),
    )
    return ref, cmp


def _extent_x(part: Part) -> float:
    return float(np.ptp(part.corners()[:, 0]))


def _changes(
    sec: _Section,
    L: float,
    fixtures: list[Part],
    objects: list[Part],
    move_m: tuple[float, float],
    rng: np.random.Generator,
) -> tuple[list[Change], list[ChangeInfo]]:
    changes: list[Change] = []
    infos: list[ChangeInfo] = []
    used: set[str] = set()
    candidates = [
        p
        for p in fixtures + objects
        if p.name.startswith(("bracket", "tray_", "object", "rib", "joint"))
    ]
    # Sectioned trays and brackets can move or go; whole-length trays cannot.
    candidates = [p for p in candidates if _extent_x(p) < 4.0]
    for k in range(int(rng.integers(1, 4))):
        kind = str(rng.choice(("appear", "remove", "move", "move")))
        if kind != "appear":
            free = [p for p in candidates if p.name not in used]
            if not free:
                kind = "appear"
        if kind == "appear":
            part = _random_object(f"new_{k}", sec, L, rng)
            size = tuple(float(v) for v in rng.uniform(0.03, 0.2, 3))
            part = part.model_copy(update={"size_m": size})
            changes.append(Change(kind="add", part=part))
            infos.append(
                ChangeInfo(
                    name=part.name, kind="appeared", magnitude_m=min(size), size_x_m=_extent_x(part)
                )
            )
            continue
        target = free[int(rng.integers(len(free)))]
        used.add(target.name)
        if kind == "remove":
            changes.append(Change(kind="remove", target=target.name))
            infos.append(
                ChangeInfo(
                    name=target.name,
                    kind="missing",
                    magnitude_m=min(target.size_m),
                    size_x_m=_extent_x(target),
                )
            )
            continue
        length = float(rng.uniform(*move_m))
        direction = str(rng.choice(("x", "across", "wall")))
        if direction == "x":
            d = np.array([1.0, 0.0, 0.0]) * rng.choice((-1.0, 1.0))
        elif direction == "across":
            # out of the wall or off the floor: along the part's own y (its normal)
            d = target.rotation()[:, 1] * rng.choice((-1.0, 1.0))
        else:
            d = target.rotation()[:, 2] * rng.choice((-1.0, 1.0))
        d = d * length
        changes.append(
            Change(kind="move", target=target.name, displacement_m=tuple(float(v) for v in d))
        )
        infos.append(
            ChangeInfo(
                name=target.name,
                kind="displaced",
                magnitude_m=length,
                size_x_m=_extent_x(target),
                move_x_m=float(d[0]),
            )
        )
    return changes, infos


def random_scenario(
    seed: int,
    family: Family | None = None,
    *,
    changed: bool | None = None,
    move_m: tuple[float, float] = (0.025, 0.06),
) -> Scenario:
    """A drawn pair (see the module docstring). ``family`` None draws a tuning family for a
    tuning seed and any family for an evaluation seed; ``changed`` None draws it (70 %)."""
    rng = np.random.default_rng([seed, 20261212])
    if family is None:
        pool = TUNING_FAMILIES if seed < EVALUATION_SEED_START else FAMILIES
        family = pool[int(rng.integers(len(pool)))]
    if seed < EVALUATION_SEED_START and family in HELD_OUT_FAMILIES:
        raise ValueError(f"family {family!r} is held out: evaluation seeds only")
    if family == "corridor":
        dims = {"width": float(rng.uniform(1.8, 4.0)), "height": float(rng.uniform(2.2, 4.0))}
    elif family == "tube":
        dims = {"radius": float(rng.uniform(1.2, 2.2))}
    else:
        dims = {"width": float(rng.uniform(2.4, 4.0)), "spring": float(rng.uniform(1.0, 2.0))}
    sec = _Section(family, dims)
    L = float(rng.uniform(10.0, 25.0))
    fixtures, objects = _fixtures(sec, L, rng)
    niches: list[Niche] = []
    if family != "tube" and rng.random() < 0.4:
        top = dims.get("height", dims.get("spring", 2.0))
        for _ in range(int(rng.integers(1, 3))):
            z0 = float(rng.uniform(0.0, 0.5))
            niches.append(
                Niche(
                    x_m=float(rng.uniform(1.0, L - 3.0)),
                    length_m=float(rng.uniform(0.5, 1.5)),
                    z0_m=z0,
                    z1_m=min(top - 0.2, z0 + float(rng.uniform(1.0, 2.0))),
                    depth_m=float(rng.uniform(0.2, 0.5)),
                    side=str(rng.choice(("left", "right"))),
                )
            )
        niches.sort(key=lambda n: (n.side, n.x_m))
        niches = [
            n
            for i, n in enumerate(niches)
            if i == 0
            or n.side != niches[i - 1].side
            or n.x_m > niches[i - 1].x_m + niches[i - 1].length_m + 0.3
        ]
    scene_kw: dict[str, Any] = {
        "kind": family,
        "length_m": L,
        "guideway": bool(rng.random() < 0.5),
        "cable_tray": False,
        "brackets": False,
        "pillars": (),
        "extra_parts": tuple(fixtures + objects),
        "niches": tuple(niches),
    }
    if family == "corridor":
        scene_kw.update(width_m=dims["width"], height_m=dims["height"])
    elif family == "tube":
        scene_kw.update(diameter_m=2 * dims["radius"])
    else:
        scene_kw.update(width_m=dims["width"], spring_height_m=dims["spring"])
    scene = SceneParams(**scene_kw)
    sensor, _ = _sensor(sec, rng)
    ref_mover, cmp_mover = _movers(rng)
    is_changed = bool(rng.random() < 0.7) if changed is None else changed
    changes, infos = _changes(sec, L, fixtures, objects, move_m, rng) if is_changed else ([], [])
    params = SimulationParams(
        scene=scene,
        sensor=sensor,
        reference_mover=ref_mover,
        comparison_mover=cmp_mover,
        changes=tuple(changes),
        seed=seed,
    )
    spacing = max(ref_mover.speed_mps, cmp_mover.speed_mps) / sensor.rotation_hz
    text = (
        f"{family} {L:.1f} m, scanner at ({sensor.mount.translation_m[1]:+.2f}, "
        f"{sensor.mount.translation_m[2]:.2f}) m, {sensor.fov_deg:g} deg, "
        f"{sensor.rotation_hz:g} Hz, "
        f"{ref_mover.speed_mps:.2f} m/s, {len(fixtures)} fixtures, {len(objects)} objects, "
        f"{len(changes)} changes"
    )
    return Scenario(
        family=family,
        seed=seed,
        params=params,
        changes=tuple(infos),
        line_spacing_m=spacing,
        description=text,
    )
