"""Scenes of the simulator, built from boxes and polygonal cylinders.

Scene frame: x along the tube from the scene's start (the tube chainage of x = 0 is
``SceneParams.chainage_m``), y across (left +), z up from the floor / the tube's lowest point.

- "corridor": the seed paper's test site (Sec. 4): 2.2 m wide, 3 m high, 15 m long, with floor,
  walls and ceiling; stable fixtures (wall brackets every 2.5 m on both walls, a cable tray on the
  right wall, the 50 cm guideway rail on the floor); movable square pillars of 5, 10 and 15 cm.
- "tube": a circular tube 3.5 m across (the inner surface of a polygonal cylinder), 24 m long,
  brackets on both walls every 3 m, a cable tray on the right wall, a guideway beam at the bottom.

The shells run ``margin_m`` beyond both ends so that every beam near an end still hits something.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, Field, model_validator

from tubewatch.scan.assemble import rpy_to_matrix

Vec3 = tuple[float, float, float]
Category = Literal["structure", "fixture", "object"]


class Part(BaseModel, frozen=True):
    """One rigid piece of a scene, in the scene frame.

    shape "box": size_m = extents along the part's own x, y, z. "cylinder" (closed) and "tube"
    (open, seen from inside): the axis is the part's own x; size_m = (length, diameter, diameter).
    "ring": a closed annulus about the part's own x (a rib or joint around a tube); size_m =
    (length, outer diameter, inner diameter). ``arc_deg`` limits a tube or ring to an arc of
    angles (from the part's own +y towards +z), e.g. the arch of a horseshoe tunnel.
    The part is rotated by rpy_deg (about its centre, fixed axes x, y, z) and then placed at
    centre_m. reflectivity in [0, 1] scales the simulated intensity.
    """

    name: str = Field(min_length=1)
    category: Category = "object"
    shape: Literal["box", "cylinder", "tube", "ring"] = "box"
    centre_m: Vec3
    size_m: Vec3
    rpy_deg: Vec3 = (0.0, 0.0, 0.0)
    reflectivity: float = Field(0.5, ge=0.0, le=1.0)
    sides: int = Field(24, ge=3, le=4096)
    """Polygon sides of a cylinder, tube or ring (of the whole circle, also for an arc)."""
    arc_deg: tuple[float, float] | None = None

    @model_validator(mode="after")
    def _positive_size(self) -> Part:
        if min(self.size_m) <= 0.0:
            raise ValueError(f"part {self.name!r}: size_m must be positive, got {self.size_m}")
        if self.shape == "ring" and not self.size_m[2] < self.size_m[1]:
            raise ValueError(f"part {self.name!r}: a ring's inner diameter must be below its outer")
        if self.arc_deg is not None and (
            self.shape not in ("tube", "ring") or not self.arc_deg[0] < self.arc_deg[1]
        ):
            raise ValueError(f"part {self.name!r}: arc_deg needs a tube or ring and start < end")
        return self

    def rotation(self) -> NDArray[np.float64]:
        """(3, 3) part -> scene rotation."""
        return rpy_to_matrix(*np.radians(self.rpy_deg))

    def corners(self) -> NDArray[np.float64]:
        """(8, 3) corners of the part's own bounding box, scene frame, metres."""
        signs = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], float)
        local = 0.5 * signs * np.asarray(self.size_m)
        return np.asarray(local @ self.rotation().T + np.asarray(self.centre_m), dtype=np.float64)

    def moved(self, displacement_m: Vec3) -> Part:
        """The same part, translated."""
        c = np.asarray(self.centre_m) + np.asarray(displacement_m)
        return self.model_copy(update={"centre_m": (float(c[0]), float(c[1]), float(c[2]))})

    def mesh(self) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
        """Triangle mesh in the scene frame: vertices (V, 3) metres, triangles (T, 3) indices."""
        if self.shape == "box":
            vertices, triangles = _box_mesh(np.asarray(self.size_m))
        elif self.shape == "ring":
            length, d_out, d_in = self.size_m
            vertices, triangles = _ring_mesh(length, d_out / 2, d_in / 2, self.sides, self.arc_deg)
        elif self.arc_deg is not None:
            length, dy, _ = self.size_m
            vertices, triangles = _arc_mesh(length, dy / 2, self.sides, self.arc_deg)
        else:
            length, dy, dz = self.size_m
            vertices, triangles = _cylinder_mesh(
                length, dy / 2, dz / 2, self.sides, self.shape == "tube"
            )
        return vertices @ self.rotation().T + np.asarray(self.centre_m), triangles


def _box_mesh(size: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    # Corner index = 4 i + 2 j + k for signs (i, j, k) along (x, y, z); two triangles per face.
    signs = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], float)
    faces = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    tris = [(a, b, c) for a, b, c, d in faces] + [(a, c, d) for a, b, c, d in faces]
    return 0.5 * signs * size, np.array(tris, dtype=np.int64)


def _cylinder_mesh(
    length: float, ry: float, rz: float, sides: int, open_ends: bool
) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    a = 2 * np.pi * np.arange(sides) / sides
    ring = np.stack([np.zeros(sides), ry * np.cos(a), rz * np.sin(a)], axis=1)
    ends = [ring + [-length / 2, 0, 0], ring + [length / 2, 0, 0]]
    i = np.arange(sides)
    n = (i + 1) % sides
    tris = [np.stack([i, n, sides + i], 1), np.stack([n, sides + n, sides + i], 1)]
    vertices = np.concatenate(ends)
    if not open_ends:
        centres = np.array([[-length / 2, 0, 0], [length / 2, 0, 0]])
        vertices = np.concatenate([vertices, centres])
        c0, c1 = 2 * sides, 2 * sides + 1
        tris += [np.stack([np.full(sides, c0), n, i], 1)]
        tris += [np.stack([np.full(sides, c1), sides + i, sides + n], 1)]
    return vertices, np.concatenate(tris).astype(np.int64)


def _arc_angles(sides: int, arc_deg: tuple[float, float] | None) -> NDArray[np.float64]:
    if arc_deg is None:
        return np.asarray(2 * np.pi * np.arange(sides) / sides)
    a0, a1 = np.radians(arc_deg)
    n = max(2, int(np.ceil(sides * (a1 - a0) / (2 * np.pi))) + 1)
    return np.asarray(np.linspace(a0, a1, n))


def _strip(n: int, base_a: int, base_b: int, closed: bool) -> list[NDArray[np.int64]]:
    """Two triangles per quad between rings of n vertices starting at base_a and base_b."""
    i = np.arange(n if closed else n - 1)
    j = (i + 1) % n
    return [
        np.stack([base_a + i, base_a + j, base_b + i], 1),
        np.stack([base_a + j, base_b + j, base_b + i], 1),
    ]


def _arc_mesh(
    length: float, r: float, sides: int, arc_deg: tuple[float, float]
) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    a = _arc_angles(sides, arc_deg)
    ring = np.stack([np.zeros(len(a)), r * np.cos(a), r * np.sin(a)], axis=1)
    vertices = np.concatenate([ring + [-length / 2, 0, 0], ring + [length / 2, 0, 0]])
    return vertices, np.concatenate(_strip(len(a), 0, len(a), False)).astype(np.int64)


def _ring_mesh(
    length: float, r_out: float, r_in: float, sides: int, arc_deg: tuple[float, float] | None
) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """A closed annular solid: inner and outer surfaces, both end faces (and an arc's ends)."""
    a = _arc_angles(sides, arc_deg)
    n = len(a)
    closed = arc_deg is None
    rings = []
    for x in (-length / 2, length / 2):
        for r in (r_in, r_out):
            rings.append(np.stack([np.full(n, x), r * np.cos(a), r * np.sin(a)], axis=1))
    vertices = np.concatenate(rings)  # 0: x- inner, 1: x- outer, 2: x+ inner, 3: x+ outer
    tris = []
    for pa, pb in ((0, 2), (1, 3), (0, 1), (2, 3)):
        tris += _strip(n, pa * n, pb * n, closed)
    if not closed:
        for k in (0, n - 1):  # the arc's two end caps
            q = [k, n + k, 3 * n + k, 2 * n + k]
            tris.append(np.array([[q[0], q[1], q[2]], [q[0], q[2], q[3]]]))
    return vertices, np.concatenate(tris).astype(np.int64)


class Niche(BaseModel, frozen=True):
    """A recess in a corridor wall (or a horseshoe tunnel's wall): it opens at x_m along x for
    length_m, from z0_m to z1_m, depth_m deep, on the left (+y) or right (-y) wall."""

    x_m: float
    length_m: float = Field(gt=0.0)
    z0_m: float = Field(ge=0.0)
    z1_m: float
    depth_m: float = Field(gt=0.0)
    side: Literal["left", "right"] = "left"


class PillarSpec(BaseModel, frozen=True):
    """A square pillar standing on the floor (the paper's movable objects, Sec. 4)."""

    name: str = Field(min_length=1)
    width_m: float = Field(gt=0.0)
    height_m: float = Field(1.0, gt=0.0)
    x_m: float
    y_m: float


_SCENE_DEFAULTS: dict[str, dict[str, float]] = {
    "corridor": {"length_m": 15.0, "bracket_spacing_m": 2.5},
    "tube": {"length_m": 24.0, "bracket_spacing_m": 3.0},
    "horseshoe": {"length_m": 15.0, "bracket_spacing_m": 3.0, "width_m": 3.0},
}


class SceneParams(BaseModel, frozen=True):
    """What the scene holds. Fields left unset get the defaults of ``kind`` (stored resolved)."""

    kind: Literal["corridor", "tube", "horseshoe"] = "corridor"
    length_m: float = Field(15.0, gt=0.0)
    """Corridor 15 m, tube 24 m by default."""
    chainage_m: float = 0.0
    """Tube chainage of the scene's x = 0."""
    width_m: float = Field(2.2, gt=0.5)
    """Corridor and horseshoe (between the walls)."""
    height_m: float = Field(3.0, gt=0.5)
    """Corridor only."""
    spring_height_m: float = Field(1.5, gt=0.0)
    """Horseshoe only: height of the walls, where the semicircular arch (radius width / 2)
    springs from."""
    diameter_m: float = Field(3.5, gt=0.5)
    """Tube only (inner diameter; the polygon's vertices lie on this circle)."""
    tube_sides: int = Field(128, ge=8)
    bracket_spacing_m: float = Field(2.5, gt=0.0)
    """Corridor 2.5 m, tube 3 m by default; the first bracket is half a spacing in."""
    bracket_size_m: Vec3 = (0.08, 0.12, 0.20)
    """Along x, out of the wall, along the wall."""
    bracket_height_m: float = 0.9
    """Height of the bracket centres above the floor / tube bottom."""
    cable_tray: bool = True
    tray_height_m: float = 1.2
    """Height of the tray's underside; it runs along the right (-y) wall."""
    guideway: bool = True
    brackets: bool = True
    """Brackets on both walls every ``bracket_spacing_m``."""
    niches: tuple[Niche, ...] = ()
    """Corridor and horseshoe walls only."""
    pillars: tuple[PillarSpec, ...] = ()
    """Corridor default: pillars of 5, 10 and 15 cm at 27 %, 50 %, 73 % of the length."""
    extra_parts: tuple[Part, ...] = ()
    """Anything else present in both runs."""
    margin_m: float = Field(1.0, ge=0.0)

    @model_validator(mode="before")
    @classmethod
    def _kind_defaults(cls, data: Any) -> Any:
        if not isinstance(data, dict):
            return data
        data = dict(data)
        kind = data.get("kind", "corridor")
        for key, value in _SCENE_DEFAULTS.get(kind, {}).items():
            data.setdefault(key, value)
        if kind == "corridor" and "pillars" not in data:
            length = float(data["length_m"])
            data["pillars"] = tuple(
                PillarSpec(name=f"pillar_{round(w * 100):02d}", width_m=w, x_m=f * length, y_m=y)
                for w, f, y in ((0.05, 0.27, 0.6), (0.10, 0.50, -0.6), (0.15, 0.73, 0.6))
            )
        return data


def scene_parts(scene: SceneParams) -> list[Part]:
    """Every part of the scene (before any change), names unique."""
    parts = {"corridor": _corridor, "tube": _tube, "horseshoe": _horseshoe}[scene.kind](scene)
    parts += [
        Part(
            name=p.name,
            category="object",
            centre_m=(p.x_m, p.y_m, p.height_m / 2),
            size_m=(p.width_m, p.width_m, p.height_m),
            reflectivity=0.6,
        )
        for p in scene.pillars
    ]
    parts += list(scene.extra_parts)
    names = [p.name for p in parts]
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise ValueError(f"scene part names must be unique; repeated: {duplicates}")
    return parts


def _bracket_xs(scene: SceneParams) -> list[float]:
    if not scene.brackets:
        return []
    s = scene.bracket_spacing_m
    return [s / 2 + k * s for k in range(int(math.floor(scene.length_m / s + 0.5)))]


def _guideway_rail(scene: SceneParams) -> list[Part]:
    """The 50 cm guideway rail along the floor of a flat-floored scene (none if switched off)."""
    if not scene.guideway:
        return []
    xc, xl = scene.length_m / 2, scene.length_m + 2 * scene.margin_m
    return [
        Part(name="guideway", category="fixture", centre_m=(xc, 0, 0.04), size_m=(xl, 0.5, 0.08))
    ]


def _wall_brackets(scene: SceneParams, z_m: float) -> list[Part]:
    """A bracket on each vertical side wall at every bracket position, centred at height z_m."""
    bx, by, bz = scene.bracket_size_m
    W = scene.width_m
    return [
        Part(
            name=f"bracket_{side}{k:02d}",
            category="fixture",
            centre_m=(x, sign * (W / 2 - by / 2), z_m),
            size_m=(bx, by, bz),
            reflectivity=0.8,
        )
        for k, x in enumerate(_bracket_xs(scene))
        for side, sign in (("L", 1.0), ("R", -1.0))
    ]


def _corridor(scene: SceneParams) -> list[Part]:
    L, m, W, H = scene.length_m, scene.margin_m, scene.width_m, scene.height_m
    t = 0.1  # shell thickness
    xc, xl = L / 2, L + 2 * m
    shell = (
        ("floor", (xc, 0, -t / 2), (xl, W + 2 * t, t)),
        ("ceiling", (xc, 0, H + t / 2), (xl, W + 2 * t, t)),
    )
    parts = [Part(name=n, category="structure", centre_m=c, size_m=s) for n, c, s in shell]
    parts += _walls(scene, H)
    parts += _guideway_rail(scene)
    if scene.cable_tray:
        depth, thick = 0.3, 0.08
        centre = (xc, -W / 2 + depth / 2, scene.tray_height_m + thick / 2)
        parts.append(
            Part(name="cable_tray", category="fixture", centre_m=centre, size_m=(xl, depth, thick))
        )
    parts += _wall_brackets(scene, scene.bracket_height_m)
    return parts


def _walls(scene: SceneParams, top_m: float) -> list[Part]:
    """The two side walls up to ``top_m``, cut where a niche opens, with the niches' boxes."""
    L, m, W = scene.length_m, scene.margin_m, scene.width_m
    t = 0.1
    parts: list[Part] = []
    for side, sign in (("left", 1.0), ("right", -1.0)):
        y = sign * (W / 2 + t / 2)
        niches = sorted((n for n in scene.niches if n.side == side), key=lambda n: n.x_m)
        x0, k = -m, 0

        def wall(
            a: float,
            b: float,
            z0: float,
            z1: float,
            name: str,
            y: float = y,
            out: list[Part] = parts,
        ) -> None:
            if b - a > 1e-6 and z1 - z0 > 1e-6:
                out.append(
                    Part(
                        name=name,
                        category="structure",
                        centre_m=((a + b) / 2, y, (z0 + z1) / 2),
                        size_m=(b - a, t, z1 - z0),
                    )
                )

        for n in niches:
            a, b = n.x_m, n.x_m + n.length_m
            wall(x0, a, -t, top_m + t, f"wall_{side}_{k}")
            wall(a, b, -t, n.z0_m, f"wall_{side}_{k}_below")
            wall(a, b, n.z1_m, top_m + t, f"wall_{side}_{k}_above")
            back_y = sign * (W / 2 + n.depth_m + t / 2)
            depth = (n.x_m + n.length_m / 2, sign * (W / 2 + n.depth_m / 2))
            parts += [
                Part(
                    name=f"niche_{side}_{k}_back",
                    category="structure",
                    centre_m=(depth[0], back_y, (n.z0_m + n.z1_m) / 2),
                    size_m=(n.length_m + 2 * t, t, n.z1_m - n.z0_m + 2 * t),
                ),
                Part(
                    name=f"niche_{side}_{k}_floor",
                    category="structure",
                    centre_m=(depth[0], depth[1], n.z0_m - t / 2),
                    size_m=(n.length_m, n.depth_m, t),
                ),
                Part(
                    name=f"niche_{side}_{k}_top",
                    category="structure",
                    centre_m=(depth[0], depth[1], n.z1_m + t / 2),
                    size_m=(n.length_m, n.depth_m, t),
                ),
            ]
            for end, xe in (("start", a - t / 2), ("end", b + t / 2)):
                parts.append(
                    Part(
                        name=f"niche_{side}_{k}_{end}",
                        category="structure",
                        centre_m=(xe, depth[1], (n.z0_m + n.z1_m) / 2),
                        size_m=(t, n.depth_m, n.z1_m - n.z0_m),
                    )
                )
            x0, k = b, k + 1
        wall(x0, L + m, -t, top_m + t, f"wall_{side}" if not niches else f"wall_{side}_{k}")
    return parts


def _horseshoe(scene: SceneParams) -> list[Part]:
    """Flat floor, vertical walls to the spring line, a semicircular arch (radius width / 2)."""
    L, m, W, h = scene.length_m, scene.margin_m, scene.width_m, scene.spring_height_m
    t, xc, xl = 0.1, L / 2, L + 2 * m
    parts = [
        Part(
            name="floor", category="structure", centre_m=(xc, 0, -t / 2), size_m=(xl, W + 2 * t, t)
        ),
        Part(
            name="arch",
            category="structure",
            shape="tube",
            centre_m=(xc, 0, h),
            size_m=(xl, W, W),
            arc_deg=(-2.0, 182.0),
            sides=128,
        ),
    ]
    parts += _walls(scene, h)
    parts += _guideway_rail(scene)
    parts += _wall_brackets(scene, min(scene.bracket_height_m, h - scene.bracket_size_m[2]))
    return parts


def _tube(scene: SceneParams) -> list[Part]:
    L, m, R = scene.length_m, scene.margin_m, scene.diameter_m / 2
    xc, xl = L / 2, L + 2 * m
    parts = [
        Part(
            name="tube_wall",
            category="structure",
            shape="tube",
            centre_m=(xc, 0, R),
            size_m=(xl, 2 * R, 2 * R),
            sides=scene.tube_sides,
        )
    ]
    if scene.guideway:
        # The beam sinks 5 cm into the curved bottom so no gap shows under its edges.
        parts.append(
            Part(name="guideway", category="fixture", centre_m=(xc, 0, 0.05), size_m=(xl, 0.6, 0.2))
        )
    if scene.cable_tray:
        depth, thick, z0 = 0.3, 0.08, scene.tray_height_m
        wall_y = math.sqrt(max(R**2 - (z0 - R) ** 2, 0.0))
        embed = 0.06  # into the wall, which curves away above and below
        y_in = -wall_y + depth
        centre = (xc, (y_in - wall_y - embed) / 2, z0 + thick / 2)
        size = (xl, depth + embed, thick)
        parts.append(Part(name="cable_tray", category="fixture", centre_m=centre, size_m=size))
    bx, by, bz = scene.bracket_size_m
    h = min(max(scene.bracket_height_m, 0.05), 2 * R - 0.05)
    phi = math.acos((R - h) / R)  # angle from the bottom, at the axis, to the bracket
    for k, x in enumerate(_bracket_xs(scene)):
        for side, sign in (("L", 1.0), ("R", -1.0)):
            # Radial direction u = (0, sin(a), -cos(a)); the box's own y axis points along u.
            a = sign * phi
            # 2 cm further out and 4 cm deeper: the flat back sinks into the curved wall.
            r_c = R - by / 2 + 0.02
            centre = (x, r_c * math.sin(a), R - r_c * math.cos(a))
            parts.append(
                Part(
                    name=f"bracket_{side}{k:02d}",
                    category="fixture",
                    centre_m=centre,
                    size_m=(bx, by + 0.04, bz),
                    rpy_deg=(math.degrees(a) - 90.0, 0.0, 0.0),
                    reflectivity=0.8,
                )
            )
    return parts


class Change(BaseModel, frozen=True):
    """A difference of the comparison run's scene from the reference.

    kind "move": ``target`` is translated by ``displacement_m`` (x, y, z, metres, scene frame);
    "remove": ``target`` is gone; "add": ``part`` is new (e.g. a 5-10 cm object on the guideway).
    """

    kind: Literal["move", "remove", "add"]
    target: str | None = None
    part: Part | None = None
    displacement_m: Vec3 = (0.0, 0.0, 0.0)

    @model_validator(mode="after")
    def _consistent(self) -> Change:
        if self.kind == "add":
            if self.part is None or self.target is not None:
                raise ValueError("an 'add' change needs `part` (the new object) and no `target`")
        elif self.target is None or self.part is not None:
            raise ValueError(f"a {self.kind!r} change needs `target` (a part name) and no `part`")
        if self.kind == "move" and not any(self.displacement_m):
            raise ValueError(f"moving {self.target!r} by (0, 0, 0) is no change")
        return self

    @property
    def name(self) -> str:
        """The name of the changed part."""
        return self.part.name if self.part is not None else str(self.target)


def apply_changes(parts: Sequence[Part], changes: Sequence[Change]) -> list[Part]:
    """The parts of the comparison scene. Unknown targets, name clashes and a part changed twice
    raise ValueError naming the part."""
    out = {p.name: p for p in parts}
    seen: set[str] = set()
    for change in changes:
        name = change.name
        if name in seen:
            raise ValueError(f"part {name!r} is changed more than once")
        seen.add(name)
        if change.kind == "add":
            if name in out:
                raise ValueError(
                    f"cannot add part {name!r}: the scene already has one of that name"
                )
            assert change.part is not None
            out[name] = change.part
        elif name not in out:
            raise ValueError(f"cannot {change.kind} part {name!r}: no such part in the scene")
        elif change.kind == "remove":
            del out[name]
        else:
            out[name] = out[name].moved(change.displacement_m)
    return list(out.values())
