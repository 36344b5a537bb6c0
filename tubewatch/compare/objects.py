"""Anomaly objects: changed points grouped into things an operator can act on.

Changed points of each direction are grouped by connected voxels (26-neighbourhood), and where
scan lines are sparse, across neighbouring lines whose pieces share a cross-section; groups too
small to be an object (noise, a single stray line) are dropped. A missing group and an appeared
group close to each other are one object that moved: kind "displaced".
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import Literal, TypedDict

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict
from scipy import ndimage

from tubewatch.scan.types import Vector3, as_vector3

AnomalyKind = Literal["appeared", "missing", "displaced", "intrusion"]
"""appeared: new in the comparison; missing: gone from it; displaced: moved (a pair of both, or
one end whose cross-section is still beside it); intrusion: inside the vehicle envelope."""
Severity = Literal["low", "medium", "high", "critical"]


class ObjectParams(BaseModel):
    """Grouping settings; lengths in metres."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    cluster_voxel_m: float = 0.04
    """Changed points in touching voxels of this size form one group."""
    bridge_lines_up_to_m: float = 0.06
    """Along x the voxels are at least 1.25 scan-line spacings long where lines are up to this
    far apart, so the same object seen on consecutive lines is one group whatever the lines'
    phase (two lines 50 mm apart could fall in 4 cm voxels with an empty one between). Not
    beyond: lines 9 cm apart joined stray one-line groups into false two-line objects; there
    groups join across lines only where their cross-sections overlap (``join_overlap``)."""
    join_overlap: float = 0.5
    """Where lines are sparser than ``bridge_lines_up_to_m``, groups on neighbouring lines are
    one object when their cross-sections overlap by this share of the smaller one, and each
    holds ``min_points`` (each line's piece is evidence enough to be an object by itself)."""
    min_points: int = 15
    min_partner_points: int = 4
    """A smaller group still counts as the other half of a displacement (a move along x often
    shows as a full sliver at one end and a few points at the other)."""
    pair_distance_m: float = 0.20
    """An appeared and a missing group whose boxes lie this close are one displaced object."""
    single_line_max_spacing_m: float = 0.03
    """Where lines are farther apart than this, a change seen on one line only is not raised
    (it is counted as unconfirmed): the other scan's lines either side of it are too far
    apart to vouch that nothing stood there. Scan slower to confirm."""
    severity_high_m: float = 0.10
    severity_medium_m: float = 0.05


class AnomalyJSON(TypedDict):
    """:meth:`Anomaly.to_json_dict`: one entry of a comparison's ``anomalies`` (metres)."""

    id: int
    kind: AnomalyKind
    centroid: list[float]
    bbox_min: list[float]
    bbox_max: list[float]
    chainage_m: float
    max_deviation_m: float
    mean_deviation_m: float
    n_points: int
    severity: Severity
    in_envelope: bool
    displacement_m: list[float] | None
    n_points_comparison: int
    n_points_reference: int


@dataclass(frozen=True)
class Anomaly:
    """One anomaly. Coordinates are metres in the reference cloud's local frame; ``chainage_m``
    adds the reference origin's x (the segment's position in the tube)."""

    id: int
    kind: AnomalyKind
    centroid: Vector3
    bbox_min: Vector3
    bbox_max: Vector3
    chainage_m: float
    max_deviation_m: float
    mean_deviation_m: float
    n_points: int
    severity: Severity
    in_envelope: bool = False
    displacement_m: Vector3 | None = None
    n_points_comparison: int = 0
    n_points_reference: int = 0
    notes: tuple[str, ...] = field(default_factory=tuple)

    def to_json_dict(self) -> AnomalyJSON:
        return {
            "id": self.id,
            "kind": self.kind,
            "centroid": list(self.centroid),
            "bbox_min": list(self.bbox_min),
            "bbox_max": list(self.bbox_max),
            "chainage_m": self.chainage_m,
            "max_deviation_m": self.max_deviation_m,
            "mean_deviation_m": self.mean_deviation_m,
            "n_points": self.n_points,
            "severity": self.severity,
            "in_envelope": self.in_envelope,
            "displacement_m": list(self.displacement_m) if self.displacement_m else None,
            "n_points_comparison": self.n_points_comparison,
            "n_points_reference": self.n_points_reference,
        }


@dataclass(frozen=True, eq=False)
class Grouping:
    """Groups of one direction: labels (N,) int32 (-1: not in a kept group), one entry per group."""

    labels: NDArray[np.int32]
    n_groups: int

    @cached_property
    def members(self) -> list[NDArray[np.intp]]:
        """Per group, the indices of its points in ascending order (one sort for all groups,
        not a pass over every point per group). Only the grouped points are sorted: the
        stable sort of the whole cloud's labels puts the -1s first and then these, in the same
        order (a 6 M-point scan's labels are nearly all -1)."""
        grouped = np.flatnonzero(self.labels >= 0)
        order = np.take(grouped, np.argsort(self.labels[grouped], kind="stable"))
        bounds = np.searchsorted(self.labels[order], np.arange(self.n_groups + 1))
        return [order[bounds[g] : bounds[g + 1]] for g in range(self.n_groups)]


def group_points(
    points: NDArray[np.floating],
    changed: NDArray[np.bool_],
    params: ObjectParams,
    min_points: int | None = None,
    line_spacing_m: float = 0.0,
) -> Grouping:
    """Connected components of the changed points (N, 3) on a voxel grid, of at least
    ``min_points`` (default ``params.min_points``) points; ``line_spacing_m`` is the spacing
    of the scan lines these points lie on (see ``ObjectParams.bridge_lines_up_to_m``)."""
    labels = np.full(len(points), -1, dtype=np.int32)
    idx = np.flatnonzero(changed)
    if len(idx) == 0:
        return Grouping(labels, 0)
    p = np.asarray(points[idx], dtype=np.float64)
    cell = np.full(3, params.cluster_voxel_m)
    if 0.0 < line_spacing_m <= params.bridge_lines_up_to_m:
        cell[0] = max(cell[0], 1.25 * line_spacing_m)
    v = np.floor(p / cell).astype(np.int64)
    lo = v.min(axis=0)
    v -= lo
    shape = tuple(int(s) for s in v.max(axis=0) + 1)
    grid = np.zeros(shape, dtype=bool)
    grid[v[:, 0], v[:, 1], v[:, 2]] = True
    comp, n = ndimage.label(grid, structure=np.ones((3, 3, 3), dtype=bool))
    lab = comp[v[:, 0], v[:, 1], v[:, 2]] - 1
    if line_spacing_m > params.bridge_lines_up_to_m and n > 1:
        lab, n = _join_across_lines(p, lab, n, line_spacing_m, params)
    counts = np.bincount(lab, minlength=n)
    keep = counts >= (params.min_points if min_points is None else min_points)
    remap = np.full(n, -1, dtype=np.int32)
    remap[keep] = np.arange(int(keep.sum()), dtype=np.int32)
    labels[idx] = remap[lab]
    return Grouping(labels, int(keep.sum()))


def _join_across_lines(
    p: NDArray[np.float64],
    lab: NDArray[np.int64],
    n: int,
    spacing_m: float,
    params: ObjectParams,
) -> tuple[NDArray[np.int64], int]:
    """Where lines lie farther apart than ``bridge_lines_up_to_m``, one object seen on several
    lines is one group per line. Groups on neighbouring lines (within 1.25 spacings along x)
    join when their cross-sections overlap: each covers at least ``join_overlap`` of the
    smaller one's box in y and z (grown by a cluster voxel), and each holds ``min_points``.
    Stray groups on two lines rarely share a footprint; an object's slices do. So do the
    few-point slivers that mixed pixels leave along anything that runs along the tube (a
    pipe's or a cable's edge), line after line: they stay apart, as does such a sliver beside
    a one-line piece it would otherwise turn into a two-line object. A tray moved across the
    tube leaves a full sliver of its edge on every line: those join. (Tuning seeds 0-119: with
    no condition on the pieces 44 false anomalies, on pipes and cables; with each piece
    spanning 8 cm across, the rule this replaces, a tray moved 52 mm on lines 136 mm apart
    stayed nine unconfirmed pieces of 57-63 points.)"""
    lo = np.full((n, 3), np.inf)
    hi = np.full((n, 3), -np.inf)
    np.minimum.at(lo, lab, p)
    np.maximum.at(hi, lab, p)
    grow = params.cluster_voxel_m / 2
    lo_yz, hi_yz = lo[:, 1:] - grow, hi[:, 1:] + grow
    area = np.prod(hi_yz - lo_yz, axis=1)
    solid = np.bincount(lab, minlength=n) >= params.min_points
    parent = np.arange(n)

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = int(parent[i])
        return i

    order = np.argsort(lo[:, 0])
    reach = 1.25 * spacing_m
    for k, i in enumerate(order):
        if not solid[i]:
            continue
        for j in order[k + 1 :]:
            if lo[j, 0] - hi[i, 0] > reach:
                break
            inter = np.clip(
                np.minimum(hi_yz[i], hi_yz[j]) - np.maximum(lo_yz[i], lo_yz[j]), 0, None
            )
            if solid[j] and np.prod(inter) >= params.join_overlap * min(area[i], area[j]):
                parent[root(int(j))] = root(int(i))
    roots = np.array([root(i) for i in range(n)])
    _, joined = np.unique(roots, return_inverse=True)
    return joined[lab], int(joined.max()) + 1


@dataclass(frozen=True)
class _Group:
    kind: AnomalyKind
    points: NDArray[np.float64]
    deviation: NDArray[np.float64]

    @property
    def bbox(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        return self.points.min(axis=0), self.points.max(axis=0)


def _groups_of(
    kind: AnomalyKind,
    points: NDArray[np.float64],
    deviation_m: NDArray[np.floating],
    grouping: Grouping,
) -> list[_Group]:
    """One _Group per group of ``grouping``: its points and their |deviation| (NaN as 0)."""
    return [
        _Group(kind, points[idx], np.abs(np.nan_to_num(deviation_m[idx], nan=0.0)))
        for idx in grouping.members
    ]


def _indices(grouping: Grouping, ids: list[int]) -> NDArray[np.intp]:
    """The points of groups ``ids`` of ``grouping``."""
    if not ids:
        return np.zeros(0, np.intp)
    return np.concatenate([grouping.members[i] for i in ids])


def _box_gap(a: _Group, b: _Group) -> float:
    amin, amax = a.bbox
    bmin, bmax = b.bbox
    gap = np.maximum(0.0, np.maximum(amin - bmax, bmin - amax))
    return float(np.linalg.norm(gap))


def build_anomalies(
    comparison_points: NDArray[np.floating],
    comparison_deviation_m: NDArray[np.floating],
    comparison_groups: Grouping,
    reference_points: NDArray[np.floating],
    reference_deviation_m: NDArray[np.floating],
    reference_groups: Grouping,
    params: ObjectParams,
    *,
    chainage_origin_m: float = 0.0,
    in_envelope: NDArray[np.bool_] | None = None,
    comparison_line_spacing_m: float = 0.0,
    reference_line_spacing_m: float = 0.0,
    comparison_min_extent_x_m: float = 0.0,
    reference_min_extent_x_m: float = 0.0,
    comparison_line_after_m: NDArray[np.floating] | None = None,
    reference_line_after_m: NDArray[np.floating] | None = None,
) -> Objects:
    """Anomalies from both directions' groups, with per-point anomaly ids for each cloud.

    Returns the anomalies, comparison labels (M,) and reference labels (N,), -1 where a point
    belongs to no anomaly. ``in_envelope`` (M,) marks comparison points inside the vehicle
    envelope: an anomaly touching it is critical. ``*_min_extent_x_m``: a group of that
    direction narrower than this along x does not stand alone (the other scan's lines were too
    sparse to have seen it) unless the other scan had a line inside it: ``*_line_after_m``
    (per point of that cloud; see ``DirectionResult``).
    """
    cmp = np.asarray(comparison_points, dtype=np.float64)
    ref = np.asarray(reference_points, dtype=np.float64)
    appeared = _groups_of("appeared", cmp, comparison_deviation_m, comparison_groups)
    missing = _groups_of("missing", ref, reference_deviation_m, reference_groups)
    crossed_a = _crossed(appeared, comparison_groups, comparison_line_after_m)
    crossed_m = _crossed(missing, reference_groups, reference_line_after_m)

    # Groups come down to ``min_partner_points``; only those of ``min_points`` stand alone,
    # and with sparse lines only those seen on two lines.
    verdict_a = [
        _verdict(a, comparison_line_spacing_m, comparison_min_extent_x_m, c, params)
        for a, c in zip(appeared, crossed_a, strict=True)
    ]
    verdict_m = [
        _verdict(m, reference_line_spacing_m, reference_min_extent_x_m, c, params)
        for m, c in zip(missing, crossed_m, strict=True)
    ]
    big_a = [v == "stands" for v in verdict_a]
    big_m = [v == "stands" for v in verdict_m]
    # Pair each missing group with the nearest appeared group within reach: a displacement.
    pairs: dict[int, int] = {}
    taken: set[int] = set()
    for mi in sorted(range(len(missing)), key=lambda i: -len(missing[i].points)):
        m = missing[mi]
        best, best_gap = -1, params.pair_distance_m
        for ai, a in enumerate(appeared):
            if ai in taken or not (big_m[mi] or big_a[ai]):
                continue
            gap = _box_gap(m, a)
            if gap <= best_gap:
                best, best_gap = ai, gap
        if best >= 0:
            pairs[mi] = best
            taken.add(best)
    cmp_labels = np.full(len(cmp), -1, dtype=np.int32)
    ref_labels = np.full(len(ref), -1, dtype=np.int32)
    env_cmp = in_envelope if in_envelope is not None else np.zeros(len(cmp), bool)
    anomalies: list[Anomaly] = []

    # Further groups of either kind within reach of a displaced pair are more of the same
    # object (another face of it, the sliver at its other end): one object, one red mark.
    joined_a: dict[int, list[int]] = {mi: [] for mi in pairs}
    joined_m: dict[int, list[int]] = {mi: [] for mi in pairs}
    gone_with: set[int] = set()

    def reach(g: _Group, mi: int) -> float:
        return min(_box_gap(g, missing[mi]), _box_gap(g, appeared[pairs[mi]]))

    if pairs:
        for ai, a in enumerate(appeared):
            if ai not in taken:
                mi = min(pairs, key=lambda k: reach(a, k))
                if reach(a, mi) <= params.pair_distance_m:
                    joined_a[mi].append(ai)
                    taken.add(ai)
        for mj, m in enumerate(missing):
            if mj not in pairs:
                mi = min(pairs, key=lambda k: reach(m, k))
                if reach(m, mi) <= params.pair_distance_m:
                    joined_m[mi].append(mj)
                    gone_with.add(mj)

    def add(kind: AnomalyKind, a_ids: list[int], m_ids: list[int]) -> None:
        """One anomaly of these appeared and missing groups; the first of each is the
        object's main part (its place, and with both, its displacement)."""
        a = appeared[a_ids[0]] if a_ids else None
        m = missing[m_ids[0]] if m_ids else None
        parts = [appeared[i] for i in a_ids] + [missing[i] for i in m_ids]
        pts = np.vstack([g.points for g in parts])
        dev = np.concatenate([g.deviation for g in parts])
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        # The object's place: where it is now if it appeared or moved, where it was if missing.
        here = a if a is not None else m
        assert here is not None
        centre = here.points.mean(axis=0)
        in_a = _indices(comparison_groups, a_ids)
        env = bool(a_ids and env_cmp[in_a].any())
        max_dev = float(dev.max()) if len(dev) else 0.0
        disp = None
        if a is not None and m is not None:
            disp = as_vector3(a.points.mean(axis=0) - m.points.mean(axis=0))
            max_dev = max(max_dev, float(np.linalg.norm(disp)))
        aid = len(anomalies)
        cmp_labels[in_a] = aid
        ref_labels[_indices(reference_groups, m_ids)] = aid
        anomalies.append(
            Anomaly(
                id=aid,
                kind=kind,
                centroid=as_vector3(centre),
                bbox_min=as_vector3(lo),
                bbox_max=as_vector3(hi),
                chainage_m=float(chainage_origin_m + centre[0]),
                max_deviation_m=max_dev,
                mean_deviation_m=float(dev.mean()) if len(dev) else 0.0,
                n_points=int(len(pts)),
                severity=_severity(max_dev, hi - lo, env, params),
                in_envelope=env,
                displacement_m=disp,
                n_points_comparison=sum(len(appeared[i].points) for i in a_ids),
                n_points_reference=sum(len(missing[i].points) for i in m_ids),
            )
        )

    for mi, ai in pairs.items():
        add("displaced", [ai, *joined_a[mi]], [mi, *joined_m[mi]])
    for ai, a in enumerate(appeared):
        if ai not in taken and big_a[ai]:
            new: AnomalyKind = "displaced" if _present_nearby(a, ref, params) else "appeared"
            add(new, [ai], [])
    for mi, m in enumerate(missing):
        if mi not in pairs and mi not in gone_with and big_m[mi]:
            gone: AnomalyKind = "displaced" if _present_nearby(m, cmp, params) else "missing"
            add(gone, [], [mi])
    # Single-line groups that no anomaly took in (a part of a displaced object is not one).
    unconfirmed = sum(
        v == "unconfirmed" and ai not in taken for ai, v in enumerate(verdict_a)
    ) + sum(
        v == "unconfirmed" and mi not in pairs and mi not in gone_with
        for mi, v in enumerate(verdict_m)
    )
    return Objects(anomalies, cmp_labels, ref_labels, unconfirmed)


def _crossed(
    groups: list[_Group], grouping: Grouping, line_after_m: NDArray[np.floating] | None
) -> list[bool]:
    """Per group: did a line of the other scan pass inside its extent along x (beyond the
    along-track bound; ``DirectionResult.line_after_m``)?"""
    if line_after_m is None:
        return [False] * len(groups)
    return [
        bool(np.any(line_after_m[idx] < g.bbox[1][0]))
        for g, idx in zip(groups, grouping.members, strict=True)
    ]


def _verdict(
    g: _Group, spacing_m: float, min_extent_x_m: float, crossed: bool, params: ObjectParams
) -> Literal["stands", "small", "unconfirmed"]:
    """Whether a group may stand alone as an anomaly: big enough, and where lines are sparse
    seen on two lines. Seen on one sparse line only, the other scan's lines either side are too
    far apart to vouch that nothing was there: unconfirmed, not raised. Likewise a group
    narrower along x than ``min_extent_x_m`` (the other scan's lines were that far apart),
    unless a line of the other scan passed inside it (``crossed``)."""
    if len(g.points) < params.min_points:
        return "small"
    lo, hi = g.bbox
    extent_x = hi[0] - lo[0]
    one_line = extent_x < 0.5 * spacing_m
    if one_line and spacing_m > params.single_line_max_spacing_m:
        return "unconfirmed"
    if extent_x < min_extent_x_m and not crossed:
        return "unconfirmed"
    return "stands"


@dataclass(frozen=True, eq=False)
class Objects:
    """What :func:`build_anomalies` made: the anomalies, per-point anomaly ids (-1: none) of
    each cloud, and how many single-line changes were left unconfirmed (sparse lines)."""

    anomalies: list[Anomaly]
    comparison_labels: NDArray[np.int32]
    reference_labels: NDArray[np.int32]
    unconfirmed: int = 0


def _present_nearby(group: _Group, other: NDArray[np.float64], params: ObjectParams) -> bool:
    """Does the other scan hold the same cross-section a few centimetres along the tube?

    A move along x often shows at one end only (the scan plane is parallel to the faces that
    look along x). If the object's cross-section is still there within ``pair_distance_m``
    along x, the object moved; it did not appear or vanish.
    """
    lo, hi = group.bbox
    grow = np.array([params.pair_distance_m, 0.01, 0.01])
    box_lo, box_hi = lo - grow, hi + grow
    # x first, column by column: the box is a few decimetres of a scan many metres long, so
    # the full (N, 3) test runs on the few rows within its x range (the same rows, in order).
    x = other[:, 0]
    rows = np.flatnonzero((x >= box_lo[0]) & (x <= box_hi[0]))
    inside = np.take(other, rows, axis=0)
    sel = np.all((inside >= box_lo) & (inside <= box_hi), axis=1)
    if not sel.any():
        return False
    near = inside[sel]
    # The footprint across the tube must be covered, not just touched by a wall behind it.
    yz_lo, yz_hi = near[:, 1:].min(axis=0), near[:, 1:].max(axis=0)
    span = np.maximum(hi[1:] - lo[1:], 0.01)
    covered = np.minimum(yz_hi, hi[1:]) - np.maximum(yz_lo, lo[1:])
    return bool(len(near) >= len(group.points) and np.all(covered >= 0.7 * span))


def _severity(
    max_dev: float, extent: NDArray[np.float64], in_envelope: bool, params: ObjectParams
) -> Severity:
    if in_envelope:
        return "critical"
    size = max(max_dev, float(extent.max()))
    if size >= params.severity_high_m:
        return "high"
    if size >= params.severity_medium_m:
        return "medium"
    return "low"


def add_envelope_intrusions(
    objects: Objects,
    comparison_points: NDArray[np.floating],
    comparison_deviation_m: NDArray[np.floating],
    in_envelope: NDArray[np.bool_],
    params: ObjectParams,
    *,
    chainage_origin_m: float = 0.0,
) -> Objects:
    """Comparison points (M, 3) inside the vehicle envelope (``in_envelope`` (M,)) that are not
    already part of an anomaly become critical intrusions, whatever the reference says: the
    envelope must be empty. Groups of at least ``params.min_points`` count."""
    cmp = np.asarray(comparison_points, dtype=np.float64)
    labels = objects.comparison_labels.copy()
    groups = group_points(cmp, in_envelope & (labels < 0), params)
    out = list(objects.anomalies)
    for sel in groups.members:
        pts = cmp[sel]
        centre = pts.mean(axis=0)
        dev = np.abs(np.nan_to_num(np.asarray(comparison_deviation_m)[sel], nan=0.0))
        aid = len(out)
        labels[sel] = aid
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        out.append(
            Anomaly(
                id=aid,
                kind="intrusion",
                centroid=(float(centre[0]), float(centre[1]), float(centre[2])),
                bbox_min=(float(lo[0]), float(lo[1]), float(lo[2])),
                bbox_max=(float(hi[0]), float(hi[1]), float(hi[2])),
                chainage_m=chainage_origin_m + float(centre[0]),
                max_deviation_m=float(dev.max()),
                mean_deviation_m=float(dev.mean()),
                n_points=len(sel),
                severity=_severity(0.0, hi - lo, True, params),
                in_envelope=True,
                n_points_comparison=len(sel),
            )
        )
    return Objects(out, labels, objects.reference_labels, objects.unconfirmed)
