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
    The part is rotated by rpy_deg (about its centre, fixed axes x, y, z) and then placed at
    centre_m. reflectivity in [0, 1] scales the simulated intensity.
    """

    name: str = Field(min_length=1)
    category: Category = "object"
    shape: Literal["box", "cylinder", "tube"] = "box"
    centre_m: Vec3
    size_m: Vec3
    rpy_deg: Vec3 = (0.0, 0.0, 0.0)
    reflectivity: float = Field(0.5, ge=0.0, le=1.0)
    sides: int = Field(24, ge=3, le=4096)
    """Polygon sides of a cylinder or tube."""

    @model_validator(mode="after")
    def _positive_size(self) -> Part:
        if min(self.size_m) <= 0.0:
            raise ValueError(f"part {self.name!r}: size_m must be positive, got {self.size_m}")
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
}


class SceneParams(BaseModel, frozen=True):
    """What the scene holds. Fields left unset get the defaults of ``kind`` (stored resolved)."""

    kind: Literal["corridor", "tube"] = "corridor"
    length_m: float = Field(15.0, gt=0.0)
    """Corridor 15 m, tube 24 m by default."""
    chainage_m: float = 0.0
    """Tube chainage of the scene's x = 0."""
    width_m: float = Field(2.2, gt=0.5)
    """Corridor only."""
    height_m: float = Field(3.0, gt=0.5)
    """Corridor only."""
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
    parts = _corridor(scene) if scene.kind == "corridor" else _tube(scene)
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
    s = scene.bracket_spacing_m
    return [s / 2 + k * s for k in range(int(math.floor(scene.length_m / s + 0.5)))]


def _corridor(scene: SceneParams) -> list[Part]:
    L, m, W, H = scene.length_m, scene.margin_m, scene.width_m, scene.height_m
    t = 0.1  # shell thickness
    xc, xl = L / 2, L + 2 * m
    shell = (
        ("floor", (xc, 0, -t / 2), (xl, W + 2 * t, t)),
        ("ceiling", (xc, 0, H + t / 2), (xl, W + 2 * t, t)),
        ("wall_left", (xc, W / 2 + t / 2, H / 2), (xl, t, H + 2 * t)),
        ("wall_right", (xc, -W / 2 - t / 2, H / 2), (xl, t, H + 2 * t)),
    )
    parts = [Part(name=n, category="structure", centre_m=c, size_m=s) for n, c, s in shell]
    if scene.guideway:
        parts.append(
            Part(
                name="guideway", category="fixture", centre_m=(xc, 0, 0.04), size_m=(xl, 0.5, 0.08)
            )
        )
    if scene.cable_tray:
        depth, thick = 0.3, 0.08
        centre = (xc, -W / 2 + depth / 2, scene.tray_height_m + thick / 2)
        parts.append(
            Part(name="cable_tray", category="fixture", centre_m=centre, size_m=(xl, depth, thick))
        )
    bx, by, bz = scene.bracket_size_m
    for k, x in enumerate(_bracket_xs(scene)):
        for side, sign in (("L", 1.0), ("R", -1.0)):
            parts.append(
                Part(
                    name=f"bracket_{side}{k:02d}",
                    category="fixture",
                    centre_m=(x, sign * (W / 2 - by / 2), scene.bracket_height_m),
                    size_m=(bx, by, bz),
                    reflectivity=0.8,
                )
            )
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
