"""Shared scoring of the benchmarks: detections against the simulator's truth, registration errors.

A truth change is *found* when a detection's box, grown by ``MATCH_MARGIN_M`` on every side,
intersects the change's truth box before or after the change (the simulator's ``aabb_before_m`` /
``aabb_after_m``, reference frame). A detection that matches no truth change is a *false alarm*;
it is named by the scene part it sits on (the truth's ``objects`` boxes), so a report can say
"false alarm on bracket_L03" rather than "at x = 6.2 m".

Detections are anything with ``kind``, ``bbox_min`` and ``bbox_max`` (metres, reference frame):
:class:`tubewatch.compare.objects.Anomaly` and the Open3D baseline's detections alike.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

MATCH_MARGIN_M = 0.05
"""A detection's box is grown by this much before it is tested against a truth box."""
SAMPLABLE_TOL_M = 1e-6
"""Line spacing and object size closer than this count as equal (not samplable)."""
LOCATE_MARGIN_M = 0.05
"""A false alarm sits on a part when its centre lies within this distance of the part's box."""


class Detection(Protocol):
    """What scoring needs of an anomaly: its kind and axis-aligned box (reference frame, m)."""

    @property
    def kind(self) -> str: ...
    @property
    def bbox_min(self) -> Sequence[float]: ...
    @property
    def bbox_max(self) -> Sequence[float]: ...


@dataclass(frozen=True)
class Box:
    """An axis-aligned box; lo, hi (3,) metres."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]

    @staticmethod
    def of(lo: Sequence[float], hi: Sequence[float]) -> Box:
        return Box(
            (float(lo[0]), float(lo[1]), float(lo[2])), (float(hi[0]), float(hi[1]), float(hi[2]))
        )

    @staticmethod
    def from_truth(aabb: Mapping[str, Sequence[float]] | None) -> Box | None:
        """The simulator's ``{"min": [..], "max": [..]}`` box, or None."""
        return None if aabb is None else Box.of(aabb["min"], aabb["max"])

    def grown(self, margin_m: float) -> Box:
        return Box.of(np.subtract(self.lo, margin_m), np.add(self.hi, margin_m))

    def intersects(self, other: Box) -> bool:
        return bool(
            np.all(np.asarray(self.lo) <= np.asarray(other.hi))
            and np.all(np.asarray(other.lo) <= np.asarray(self.hi))
        )

    def distance_to(self, point: Sequence[float]) -> float:
        """0 inside, else the Euclidean distance from the point (3,) to the box."""
        p = np.asarray(point, dtype=np.float64)
        gap = np.maximum(0.0, np.maximum(np.asarray(self.lo) - p, p - np.asarray(self.hi)))
        return float(np.linalg.norm(gap))

    @property
    def centre(self) -> tuple[float, float, float]:
        c = 0.5 * (np.asarray(self.lo) + np.asarray(self.hi))
        return (float(c[0]), float(c[1]), float(c[2]))

    @property
    def volume(self) -> float:
        return float(np.prod(np.maximum(np.subtract(self.hi, self.lo), 0.0)))


@dataclass(frozen=True)
class ChangeScore:
    """One truth change: found or not, and the kinds of the detections that found it."""

    object: str
    truth_kind: str
    found: bool
    kinds_found: tuple[str, ...]
    samplable: bool | None = None


@dataclass(frozen=True)
class FalseAlarm:
    """A detection that matches no truth change, and the scene part it sits on."""

    kind: str
    centre_m: tuple[float, float, float]
    extent_m: tuple[float, float, float]
    on_part: str
    part_category: str


@dataclass(frozen=True)
class RunScore:
    """Everything one run scores."""

    changes: tuple[ChangeScore, ...]
    false_alarms: tuple[FalseAlarm, ...]
    n_detections: int
    scan_length_m: float

    @property
    def n_found(self) -> int:
        return sum(c.found for c in self.changes)

    @property
    def recall(self) -> float | None:
        """Share of truth changes found; None for an unchanged run."""
        return self.n_found / len(self.changes) if self.changes else None

    @property
    def false_alarms_per_100m(self) -> float:
        return 100.0 * len(self.false_alarms) / self.scan_length_m

    def to_json_dict(self) -> dict[str, Any]:
        return {
            "changes": [asdict(c) for c in self.changes],
            "false_alarms": [asdict(f) for f in self.false_alarms],
            "n_detections": self.n_detections,
            "n_false_alarms": len(self.false_alarms),
            "scan_length_m": self.scan_length_m,
            "false_alarms_per_100m": self.false_alarms_per_100m,
            "recall": self.recall,
        }


@dataclass(frozen=True)
class SimpleDetection:
    """A plain detection (the baselines produce these)."""

    kind: str
    bbox_min: tuple[float, float, float]
    bbox_max: tuple[float, float, float]
    n_points: int = 0
    extra: dict[str, Any] = field(default_factory=dict)


def detection_box(d: Detection) -> Box:
    return Box.of(d.bbox_min, d.bbox_max)


def truth_boxes(change: Mapping[str, Any]) -> list[Box]:
    """The truth boxes of one simulator change: before and / or after."""
    boxes = [
        Box.from_truth(change.get("aabb_before_m")),
        Box.from_truth(change.get("aabb_after_m")),
    ]
    return [b for b in boxes if b is not None]


def locate(point: Sequence[float], objects: Iterable[Mapping[str, Any]]) -> tuple[str, str]:
    """(name, category) of the scene part a point (3,) sits on.

    Of the parts whose reference box lies within ``LOCATE_MARGIN_M`` of the point, the smallest
    (a bracket rather than the wall it hangs on); otherwise the nearest part.
    """
    best_near: tuple[float, str, str] | None = None
    best_any: tuple[float, str, str] | None = None
    for obj in objects:
        box = Box.from_truth(obj.get("aabb_reference_m"))
        if box is None:
            continue
        d = box.distance_to(point)
        if d <= LOCATE_MARGIN_M and (best_near is None or box.volume < best_near[0]):
            best_near = (box.volume, obj["name"], obj.get("category", "?"))
        if best_any is None or d < best_any[0]:
            best_any = (d, obj["name"], obj.get("category", "?"))
    if best_near is not None:
        return best_near[1], best_near[2]
    if best_any is not None:
        return f"near {best_any[1]}", best_any[2]
    return "nothing", "?"


def score_run(
    detections: Sequence[Detection],
    truth: Mapping[str, Any],
    scan_length_m: float,
    *,
    samplable: Mapping[str, bool] | None = None,
    margin_m: float = MATCH_MARGIN_M,
) -> RunScore:
    """Score the detections of one run against the simulator's truth dict.

    scan_length_m: the length scanned (for false alarms per 100 m).
    samplable: per changed object name, whether the change was samplable (recorded, not used).
    """
    changes = list(truth.get("changes", []))
    boxes = [detection_box(d).grown(margin_m) for d in detections]
    matched = np.zeros(len(detections), dtype=bool)
    scores = []
    for change in changes:
        tboxes = truth_boxes(change)
        hits = [i for i, b in enumerate(boxes) if any(b.intersects(t) for t in tboxes)]
        matched[hits] = True
        scores.append(
            ChangeScore(
                object=str(change["object"]),
                truth_kind=str(change["kind"]),
                found=bool(hits),
                kinds_found=tuple(sorted({detections[i].kind for i in hits})),
                samplable=None if samplable is None else samplable.get(str(change["object"])),
            )
        )
    objects = truth.get("objects", [])
    false_alarms = []
    for i in np.flatnonzero(~matched):
        box = detection_box(detections[i])
        name, category = locate(box.centre, objects)
        false_alarms.append(
            FalseAlarm(
                kind=detections[i].kind,
                centre_m=box.centre,
                extent_m=tuple(float(v) for v in np.subtract(box.hi, box.lo)),  # type: ignore[arg-type]
                on_part=name,
                part_category=category,
            )
        )
    return RunScore(tuple(scores), tuple(false_alarms), len(detections), float(scan_length_m))


def line_spacing_m(speed_mps: float, rotation_hz: float) -> float:
    """Distance between successive scan lines along x."""
    return speed_mps / rotation_hz


def is_samplable(
    speed_mps: float, rotation_hz: float, object_size_m: float, move_along_x_m: float = 0.0
) -> bool:
    """The issue's rule: the line spacing is smaller than the object and, for a move with a
    component along x, smaller than that component. "Smaller" by more than SAMPLABLE_TOL_M, so
    sizes that went through float arithmetic (4.075 - 4.025) do not flip an equality."""
    spacing = line_spacing_m(speed_mps, rotation_hz)
    if not spacing < object_size_m - SAMPLABLE_TOL_M:
        return False
    move = abs(move_along_x_m)
    return not (move > 0.0 and not spacing < move - SAMPLABLE_TOL_M)


def mapping_error_m(
    T_est: NDArray[np.floating], A_true: NDArray[np.floating], points: NDArray[np.floating]
) -> float:
    """RMS over the points (N, 3) of |T_est p - A_true p| (both 4x4 affine), metres."""
    if len(points) == 0:
        return float("nan")
    D = np.asarray(T_est, dtype=np.float64) - np.asarray(A_true, dtype=np.float64)
    p = np.asarray(points, dtype=np.float64)
    diff = p @ D[:3, :3].T + D[:3, 3]
    return float(np.sqrt(np.mean(np.sum(diff**2, axis=1))))


def pose_error(T_est: NDArray[np.floating], T_true: NDArray[np.floating]) -> tuple[float, float]:
    """(translation error m, rotation error degrees) of a rigid estimate against the truth."""
    E = np.linalg.inv(np.asarray(T_true, np.float64)) @ np.asarray(T_est, np.float64)
    cos = np.clip((np.trace(E[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.linalg.norm(E[:3, 3])), float(np.degrees(np.arccos(cos)))


def fmt(value: float | None, digits: int = 1) -> str:
    """A number for a markdown table; '-' for None / NaN."""
    if value is None or (isinstance(value, float) and not np.isfinite(value)):
        return "-"
    return f"{value:.{digits}f}"


def markdown_table(header: Sequence[str], rows: Iterable[Sequence[Any]]) -> str:
    """A GitHub markdown table."""
    lines = ["| " + " | ".join(str(h) for h in header) + " |"]
    lines.append("|" + "|".join("---" for _ in header) + "|")
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def category_points(
    points: NDArray[np.floating], labels: NDArray[np.integer], parts: Sequence[Any], category: str
) -> NDArray[np.floating]:
    """The points (N, 3) whose part label (N,) names a part of ``category`` (e.g. "fixture")."""
    wanted = np.array([getattr(p, "category", None) == category for p in parts] + [False])
    lab = np.asarray(labels)
    sel = wanted[np.where(lab >= 0, lab, len(parts))]
    pts = np.asarray(points)[sel]
    return pts[np.isfinite(pts).all(axis=1)]


def core_fingerprint() -> str:
    """First 12 hex digits of a SHA-256 over the core's sources (tubewatch/**/*.py), so a result
    says which core produced it (the core may change between or during runs)."""
    import hashlib
    from pathlib import Path

    import tubewatch

    root = Path(tubewatch.__file__).resolve().parent
    digest = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        digest.update(path.relative_to(root).as_posix().encode() + b"\0" + path.read_bytes())
    return digest.hexdigest()[:12]


def emit(result: Mapping[str, Any], out: Path | None) -> None:
    """A benchmark's ending: the JSON results to ``out`` (when given), its markdown to stdout."""
    if out:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(result, indent=2, default=float) + "\n")
    print(result["markdown"])
