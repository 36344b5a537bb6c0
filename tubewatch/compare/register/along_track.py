"""Along-track alignment: where the cross-section changes (fixtures) fixes x.

A 2D scanner's plane cuts the tube across, so walls and floor say nothing about x: the encoder's
chainage, its scale error and the mount's yaw and pitch (which shift x in proportion to y and z)
stay in the comparison cloud after the cross-section fit. Fixtures do change along x: brackets,
ribs, tray sections begin and end. Each scan samples a fixture's ends to within one line
spacing, so each end allows an interval of shifts, and the shift model

    shift(x, y, z) = offset + scale * (x - xc) + shear_y * (y - yc) + shear_z * (z - zc)

must pass through every fixture's intervals at once. That is a small linear programme: the
fixtures that agree (a moved fixture does not: it is dropped, the most violated first) bound a
polytope of models; its centre is the estimate and, at any point, the farthest any model of the
polytope puts x from it is the along-track tolerance detection uses. Terms the fixtures do not
resolve stay within the mover's tolerances (the bounds), so the tolerance away from the fixtures
is honest. Without enough fixtures x keeps the encoder's value, and the tolerance says so.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from itertools import combinations
from math import comb

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict

TERMS = ("offset", "scale", "shear_y", "shear_z")


class AlongTrackParams(BaseModel):
    """Along-track settings; lengths in metres."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    window_m: float = 2.0
    """Fixtures longer than twice this (a tray seen end to end) carry no end within reach; the
    scale term needs fixtures spread over more than this."""
    search_m: float = 0.20
    """Largest shift searched (encoder offset and scale error over half a segment)."""
    cell_m: float = 0.04
    """Cross-section cells; those the reference fills along most of its length are the tube."""
    background_share: float = 0.5
    edge_margin_m: float = 0.002
    """Each end's interval is widened by this: a line grazing a fixture's end may or may not
    return from it (beam footprint, mixed pixels)."""
    inlier_m: float = 0.004
    """In the first, robust pass a fixture agrees within its interval's half-width plus this."""
    min_measurements: int = 3
    max_scale: float = 0.005
    """The encoder's scale error is within +-0.5 %."""
    max_shear: float = 0.0175
    """The mount's yaw and pitch are within +-1 degree (17.5 mm per m of y or z)."""
    unfixed_sigma_m: float = 0.03
    """x uncertainty (1 sigma) where the fixtures cannot fix x: the encoder's own error."""


@dataclass(frozen=True)
class Measurement:
    """One fixture seen in both scans: the shifts (cmp + shift = reference, metres) its start
    (at x_start_m) and its end (at x_end_m) allow, at its cross-section place (y_m, z_m)."""

    x_start_m: float
    x_end_m: float
    y_m: float
    z_m: float
    start: tuple[float, float]
    end: tuple[float, float]

    @property
    def interval(self) -> tuple[float, float]:
        return max(self.start[0], self.end[0]), min(self.start[1], self.end[1])

    @property
    def shift_m(self) -> float:
        lo, hi = self.interval
        return 0.5 * (lo + hi)

    @property
    def half_width_m(self) -> float:
        lo, hi = self.interval
        return 0.5 * (hi - lo)


@dataclass(frozen=True)
class AlongTrackFit:
    """The fitted along-track correction and its bounds.

    coefficients: (4,) offset (m), scale, shear_y, shear_z (m per m) about ``centre`` (3,);
    vertices: (V, 4) the corners of the polytope of models every agreeing fixture allows.
    ``fixed`` False: the encoder's x was kept and ``unfixed_sigma_m`` says how well it is known.
    """

    coefficients: NDArray[np.float64]
    centre: NDArray[np.float64]
    vertices: NDArray[np.float64]
    fixed: bool
    n_measurements: int
    n_inliers: int
    unfixed_sigma_m: float = 0.03
    notes: tuple[str, ...] = field(default_factory=tuple)

    def matrix(self) -> NDArray[np.float64]:
        """(4, 4) affine map acting in the reference frame: x += shift(x, y, z)."""
        d0, k, a, b = self.coefficients
        xc, yc, zc = self.centre
        S = np.eye(4)
        S[0, 0] += k
        S[0, 1] = a
        S[0, 2] = b
        S[0, 3] = d0 - k * xc - a * yc - b * zc
        return S

    def _rows(self, points: NDArray[np.floating]) -> NDArray[np.float64]:
        p = np.asarray(points, dtype=np.float64)
        return np.column_stack([np.ones(len(p)), *(p[:, i] - self.centre[i] for i in range(3))])

    def x_bound_at(self, points: NDArray[np.floating]) -> NDArray[np.float64]:
        """(N,) the farthest any model the fixtures allow puts x from the estimate, at points
        (N, 3) of the reference frame (metres); 3 sigma of the encoder where x is not fixed."""
        if not self.fixed:
            return np.full(len(points), 3.0 * self.unfixed_sigma_m)
        dev = self._rows(points) @ (self.vertices - self.coefficients).T
        return np.asarray(np.abs(dev).max(axis=1))

    def sigma_x_at(self, points: NDArray[np.floating]) -> NDArray[np.float64]:
        """(N,) a 1-sigma x uncertainty: the bound over the root of 3 (uniform within it)."""
        return self.x_bound_at(points) / np.sqrt(3.0)


def _cell_keys(points: NDArray[np.float64], cell_m: float) -> NDArray[np.int64]:
    yz = np.floor(points[:, 1:] / cell_m).astype(np.int64) + (1 << 20)
    return (yz[:, 0] << 21) | yz[:, 1]


def _subsample(points: NDArray[np.float64], n_max: int, seed: int) -> NDArray[np.float64]:
    if len(points) <= n_max:
        return points
    return points[np.random.default_rng(seed).integers(0, len(points), n_max)]


def _line_positions(x: NDArray[np.float64], spacing_m: float) -> NDArray[np.float64]:
    """x of each scan line among points (K,) of one feature: clusters of x closer than half a
    line spacing; lines of a single point and lines far from the others (strays) are dropped."""
    xs = np.sort(x)
    if len(xs) == 0:
        return xs
    groups = np.split(xs, np.flatnonzero(np.diff(xs) > 0.45 * spacing_m) + 1)
    pos = np.array([float(np.median(g)) for g in groups if len(g) >= 2])
    if len(pos) < 2:
        return pos
    gap = np.diff(pos)
    nearest = np.minimum(np.r_[np.inf, gap], np.r_[gap, np.inf])
    return pos[nearest <= 2.5 * spacing_m]


def _end_intervals(
    lr: NDArray[np.float64], lc: NDArray[np.float64], s_r: float, s_c: float
) -> tuple[float, float, float, float]:
    """The shifts d (cmp + d = reference) each end of a feature allows: (start lo, start hi,
    end lo, end hi).

    A feature's start lies after the reference line before its first one and at or before that
    first line; likewise in the comparison, shifted by d. So does its end, mirrored."""
    return (
        lr[0] - lc[0] - s_r,
        lr[0] - lc[0] + s_c,
        lr[-1] - lc[-1] - s_c,
        lr[-1] - lc[-1] + s_r,
    )


def _rows_in(rows: NDArray[np.int64], table: NDArray[np.int64]) -> NDArray[np.bool_]:
    """(K,) whether each row (K, 2) of integers is one of the rows of ``table`` (T, 2)."""
    key = (rows[:, 0] << 32) + rows[:, 1]
    return np.isin(key, (table[:, 0] << 32) + table[:, 1])


def measure_shifts(
    ref: NDArray[np.float64],
    cmp_in_ref: NDArray[np.float64],
    params: AlongTrackParams,
    line_spacing_m: float,
    comparison_line_spacing_m: float | None = None,
) -> list[Measurement]:
    """Per fixture, the x-shift that makes both scans' lines on it consistent.

    Fixtures are connected groups of the reference's points off the tube's constant
    cross-section; the comparison's points in the same cross-section cells near them are the
    same fixture. Each scan samples a fixture's ends only to within a line spacing, so each end
    gives an interval of shifts."""
    from scipy import ndimage

    s_r = line_spacing_m
    s_c = comparison_line_spacing_m or line_spacing_m
    ref = _subsample(ref, 1_200_000, 1)
    cmp = _subsample(cmp_in_ref, 1_200_000, 2)
    cell = params.cell_m
    cells_r, cells_c = _cell_keys(ref, cell), _cell_keys(cmp, cell)
    slab = np.floor((ref[:, 0] - ref[:, 0].min()) / 0.25).astype(np.int64)
    pairs = np.unique(cells_r * 100_000 + slab)
    ucells, per_cell = np.unique(pairs // 100_000, return_counts=True)
    background = ucells[per_cell >= params.background_share * (slab.max() + 1)]
    R = ref[~np.isin(cells_r, background)]
    C = cmp[~np.isin(cells_c, background)]
    if len(R) < 30 or len(C) < 30:
        return []
    # Fixtures: connected voxels of the reference's structure; along x a voxel spans more than a
    # line spacing, so that the lines on one fixture join into one.
    v = np.floor(R / np.array([max(cell, 1.6 * s_r), cell, cell])).astype(np.int64)
    v -= v.min(axis=0)
    grid = np.zeros(tuple(int(d) for d in v.max(axis=0) + 1), dtype=bool)
    grid[v[:, 0], v[:, 1], v[:, 2]] = True
    comp, n = ndimage.label(grid, structure=np.ones((3, 3, 3), dtype=bool))
    label = comp[v[:, 0], v[:, 1], v[:, 2]] - 1
    order_c = np.argsort(C[:, 0])
    C = C[order_c]
    cyz = np.floor(C[:, 1:] / cell).astype(np.int64)
    by_label = np.argsort(label, kind="stable")
    bounds = np.searchsorted(label[by_label], np.arange(n + 1))
    out: list[Measurement] = []
    for k in range(n):
        P = R[by_label[bounds[k] : bounds[k + 1]]]
        if len(P) < 30:
            continue
        x0, x1 = float(P[:, 0].min()), float(P[:, 0].max())
        if x1 - x0 > 2 * params.window_m:
            continue  # a tray seen end to end: no end of it within reach
        a, b = np.searchsorted(C[:, 0], [x0 - params.search_m, x1 + params.search_m])
        if b - a < 30:
            continue
        # The comparison's structure in the fixture's cells (and their neighbours: the fit
        # across the tube is good to millimetres, not to cell boundaries).
        own = np.unique(np.floor(P[:, 1:] / cell).astype(np.int64), axis=0)
        hit = np.zeros(b - a, dtype=bool)
        for dy in (-1, 0, 1):
            for dz in (-1, 0, 1):
                hit |= _rows_in(cyz[a:b] + np.array([dy, dz]), own)
        Q = C[a:b][hit]
        if len(Q) < 30:
            continue
        lr, lc = _line_positions(P[:, 0], s_r), _line_positions(Q[:, 0], s_c)
        if len(lr) < 1 or len(lc) < 1 or (lc[-1] - lc[0]) - (lr[-1] - lr[0]) > s_r + s_c:
            continue
        lo_s, hi_s, lo_e, hi_e = _end_intervals(lr, lc, s_r, s_c)
        if not max(lo_s, lo_e) <= min(hi_s, hi_e):
            continue  # the ends disagree: the fixture changed, or was seen differently
        c = P.mean(axis=0)
        m = params.edge_margin_m
        lo_s, hi_s, lo_e, hi_e = _end_intervals(lr, lc, s_r, s_c)
        out.append(
            Measurement(
                float(lr[0]),
                float(lr[-1]),
                float(c[1]),
                float(c[2]),
                (lo_s - m, hi_s + m),
                (lo_e - m, hi_e + m),
            )
        )
    return out


def fit_shifts(measurements: list[Measurement], params: AlongTrackParams) -> AlongTrackFit:
    """The polytope of shift models every agreeing fixture allows (module docstring)."""
    n = len(measurements)
    unfixed = AlongTrackFit(
        np.zeros(4), np.zeros(3), np.zeros((0, 4)), False, n, 0, params.unfixed_sigma_m
    )
    if n < params.min_measurements:
        return _note(
            unfixed,
            f"along-track: {n} fixtures seen in both scans, fewer than "
            f"{params.min_measurements}; x stays the encoder's",
        )
    pos = np.array([[0.5 * (m.x_start_m + m.x_end_m), m.y_m, m.z_m] for m in measurements])
    centre = pos.mean(axis=0)
    # 1. A robust first pass on the fixtures' middle shifts: a moved fixture disagrees.
    inl = _consensus(pos, measurements, centre, params)
    # 2. The exact pass: the fixtures' end intervals as linear constraints; while they cannot
    # all hold, the most violated fixture goes.
    keep = [i for i in range(n) if inl[i]]
    while len(keep) >= params.min_measurements:
        G, lo, hi, owner = _constraints([measurements[i] for i in keep], centre)
        beta, worst = _least_violation(G, lo, hi, params)
        if worst is None:
            break
        keep.pop(owner[worst])
    if len(keep) < params.min_measurements:
        return _note(
            unfixed,
            f"along-track: {n} fixtures seen in both scans, no {params.min_measurements} "
            "agree; x stays the encoder's",
        )
    agreeing = [measurements[i] for i in keep]
    G, lo, hi, _ = _constraints(agreeing, centre)
    vertices = _polytope(G, lo, hi, params)
    beta = _estimate(agreeing, centre, G, lo, hi, params)
    dev = np.abs(np.column_stack([np.ones(len(pos)), pos - centre]) @ (vertices - beta).T)
    bound = float(np.median(dev.max(axis=1)))
    note = (
        f"along-track: {len(keep)} of {n} fixtures agree; offset {beta[0] * 1000:+.1f} mm, "
        f"scale {beta[1] * 1e3:+.3f} per mille, shear y {beta[2] * 1e3:+.2f}, z "
        f"{beta[3] * 1e3:+.2f} mm per m; x within {bound * 1000:.1f} mm at the fixtures"
    )
    return AlongTrackFit(
        beta, centre, vertices, True, n, len(keep), params.unfixed_sigma_m, (note,)
    )


def _note(fit: AlongTrackFit, text: str) -> AlongTrackFit:
    return AlongTrackFit(**{**fit.__dict__, "notes": (*fit.notes, text)})


def _consensus(
    pos: NDArray[np.float64],
    measurements: list[Measurement],
    centre: NDArray[np.float64],
    params: AlongTrackParams,
) -> NDArray[np.bool_]:
    """Fixtures that agree with the model most of them agree with, on their middle shifts
    (within their half-widths plus ``inlier_m``). Every minimal subset of the resolvable terms
    proposes a model (at most 2000, drawn with fixed seeds beyond that)."""
    s = np.array([m.shift_m for m in measurements])
    tol = np.array([m.half_width_m for m in measurements]) + params.inlier_m
    n = len(s)
    terms = [0]
    if np.ptp(pos[:, 0]) >= params.window_m:
        terms.append(1)
    for j in (2, 3):
        if np.ptp(pos[:, j - 1]) >= 0.3:
            terms.append(j)
    X = np.column_stack([np.ones(n), pos - centre])[:, terms]
    best = np.zeros(n, dtype=bool)
    best_err = np.inf
    for k in range(1, len(terms) + 1):
        cols = list(range(k))
        subsets = (
            list(combinations(range(n), k))
            if comb(n, k) <= 2000
            else [tuple(np.random.default_rng(i).choice(n, k, replace=False)) for i in range(2000)]
        )
        for sub in subsets:
            A = X[np.ix_(list(sub), cols)]
            if np.linalg.matrix_rank(A) < k:
                continue
            r = np.abs(s - X[:, cols] @ np.linalg.solve(A, s[list(sub)]))
            agree = r <= tol
            err = float(np.sum(np.minimum(r / tol, 1.0)))
            if agree.sum() > best.sum() or (agree.sum() == best.sum() and err < best_err):
                best, best_err = agree, err
    return best


def _constraints(
    measurements: list[Measurement], centre: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], list[int]]:
    """Rows g (2K, 4) with lo <= g . beta <= hi: each fixture's start and end; owner: the
    fixture (index into ``measurements``) of each row."""
    rows, lo, hi, owner = [], [], [], []
    for i, m in enumerate(measurements):
        for x, (a, b) in ((m.x_start_m, m.start), (m.x_end_m, m.end)):
            rows.append([1.0, x - centre[0], m.y_m - centre[1], m.z_m - centre[2]])
            lo.append(a)
            hi.append(b)
            owner.append(i)
    return np.array(rows), np.array(lo), np.array(hi), owner


def _bounds(params: AlongTrackParams) -> list[tuple[float, float]]:
    big = params.search_m + 0.1
    return [
        (-big, big),
        (-params.max_scale, params.max_scale),
        (-params.max_shear, params.max_shear),
        (-params.max_shear, params.max_shear),
    ]


def _least_violation(
    G: NDArray[np.float64],
    lo: NDArray[np.float64],
    hi: NDArray[np.float64],
    params: AlongTrackParams,
) -> tuple[NDArray[np.float64], int | None]:
    """The model that violates the constraints least (by t metres at most); the index of the
    most violated row, or None when all hold."""
    from scipy.optimize import linprog

    k = len(G)
    # variables: beta (4), t; minimise t; lo - t <= G beta <= hi + t
    c = np.r_[np.zeros(4), 1.0]
    A = np.vstack([np.c_[G, -np.ones(k)], np.c_[-G, -np.ones(k)]])
    b = np.r_[hi, -lo]
    res = linprog(c, A_ub=A, b_ub=b, bounds=[*_bounds(params), (0, None)], method="highs")
    if not res.success:
        return np.zeros(4), int(np.argmax(hi - lo))
    beta, t = res.x[:4], float(res.x[4])
    if t <= 1e-7:
        return beta, None
    g = G @ beta
    violation = np.maximum(lo - g, g - hi)
    return beta, int(np.argmax(violation))


def _estimate(
    agreeing: list[Measurement],
    centre: NDArray[np.float64],
    G: NDArray[np.float64],
    lo: NDArray[np.float64],
    hi: NDArray[np.float64],
    params: AlongTrackParams,
) -> NDArray[np.float64]:
    """The model (4,) of the polytope nearest the weighted least-squares fit of the fixtures'
    middle shifts, whose unresolved terms are held near zero by the mover's tolerances (a
    ridge: each term's bound acts as one standard deviation of a prior)."""
    from scipy.optimize import linprog

    mid = np.array([[0.5 * (m.x_start_m + m.x_end_m), m.y_m, m.z_m] for m in agreeing])
    X = np.column_stack([np.ones(len(mid)), mid - centre])
    s = np.array([m.shift_m for m in agreeing])
    err = np.array([m.half_width_m for m in agreeing]) / np.sqrt(3.0)
    w = 1.0 / np.maximum(err, 1e-3) ** 2
    bnd = np.array([b for _, b in _bounds(params)])
    H = (X * w[:, None]).T @ X + np.diag(1.0 / bnd**2)
    beta = np.linalg.solve(H, (X * w[:, None]).T @ s)
    g = G @ beta
    if np.all((g >= lo - 1e-7) & (g <= hi + 1e-7)):
        return np.asarray(beta)
    # Outside the polytope: its nearest point (L1 distance in units of the bounds).
    k = len(G)
    Gs = G * bnd
    u0 = beta / bnd
    # variables u (4) and e (4) >= |u - u0|; minimise the sum of e
    A = np.vstack(
        [
            np.c_[Gs, np.zeros((k, 4))],
            np.c_[-Gs, np.zeros((k, 4))],
            np.c_[np.eye(4), -np.eye(4)],
            np.c_[-np.eye(4), -np.eye(4)],
        ]
    )
    b = np.r_[hi, -lo, u0, -u0]
    res = linprog(
        np.r_[np.zeros(4), np.ones(4)],
        A_ub=A,
        b_ub=b,
        bounds=[(-1, 1)] * 4 + [(0, None)] * 4,
        method="highs",
    )
    return np.asarray(res.x[:4] * bnd) if res.success else np.asarray(beta)


def _polytope(
    G: NDArray[np.float64],
    lo: NDArray[np.float64],
    hi: NDArray[np.float64],
    params: AlongTrackParams,
) -> NDArray[np.float64]:
    """The vertices (V, 4) of {beta: lo <= G beta <= hi, within the bounds}; an interior point
    comes from the Chebyshev centre, in units that make the terms comparable."""
    from scipy.optimize import linprog
    from scipy.spatial import HalfspaceIntersection

    # Scale each term to its bound so the polytope is not a needle in metre units.
    bnd = np.array([b for _, b in _bounds(params)])
    Gs = G * bnd
    eye = np.eye(4)
    # Half-spaces a . u <= b in the scaled variables u = beta / bnd.
    A = np.vstack([Gs, -Gs, eye, -eye])
    b = np.r_[hi, -lo, np.ones(4), np.ones(4)]
    norms = np.linalg.norm(A, axis=1)
    res = linprog(
        np.r_[np.zeros(4), -1.0],
        A_ub=np.c_[A, norms],
        b_ub=b,
        bounds=[(None, None)] * 4 + [(0, None)],
        method="highs",
    )
    u, radius = res.x[:4], float(res.x[4])
    if radius < 1e-9:
        # A polytope of no volume (the constraints just touch): widen it by a hair.
        return _polytope(G, lo - 1e-4, hi + 1e-4, params)
    hs = HalfspaceIntersection(np.c_[A, -b], u)
    return np.asarray(hs.intersections * bnd)


def fit_along_track(
    ref: NDArray[np.float64],
    cmp_in_ref: NDArray[np.float64],
    params: AlongTrackParams,
    line_spacing_m: float,
    comparison_line_spacing_m: float | None = None,
) -> AlongTrackFit:
    """Measure the fixtures' end intervals and fit the along-track correction."""
    found = measure_shifts(ref, cmp_in_ref, params, line_spacing_m, comparison_line_spacing_m)
    return fit_shifts(found, params)
