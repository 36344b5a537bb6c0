"""Along-track alignment: where the cross-section changes (fixtures) fixes x.

A 2D scanner's plane cuts the tube across, so walls and floor say nothing about x: the encoder's
chainage, its scale error and the mount's yaw and pitch (which shift x in proportion to y and z)
stay in the comparison cloud after the cross-section fit. Fixtures do change along x: brackets,
ribs, tray sections begin and end. Each scan samples a fixture's ends to within one line
spacing, so each fixture allows an interval of shifts (:func:`measure_shifts`), and the model

    shift(x, y, z) = offset + scale * (x - xc) + shear_y * (y - yc) + shear_z * (z - zc)

is fitted to the fixtures that agree (a moved fixture does not), each weighed by its interval
(none much tighter than the typical one), with the mover's tolerances as priors
(:func:`fit_shifts`). A fixture across which the reference's lines cannot be told apart (a
rib round a tube on helical lines) is measured in tiles of its cross-section, which together
weigh as one fixture; so do pieces at one place along x (:func:`_cross_sections`). Its
covariance, plus a delete-one-fixture jackknife of the fit (how much it rests on single
fixtures), gives x's uncertainty at every point: small at the fixtures, large where the
fixtures leave a term open (all of them at one height: no pitch). Detection takes
``bound_sigmas`` of it as its along-track tolerance. Without enough fixtures x keeps the
encoder's value, and the tolerance says so.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from itertools import combinations
from math import comb

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from tubewatch.compare.register.icp import _CHUNK, apply_transform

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
    min_cell_points: int = 3
    """A fixture fills its cross-section cells: fewer points in a cell within 5 cm along x are
    noise off a wall."""
    tile_m: float = 0.25
    """A fixture is measured in cross-section tiles this wide: a scan line is a helix (the mover
    advances one line spacing per rotation) and a yawed or pitched mount tilts it, so across a
    rib round the tube one line's x spreads over most of a spacing and the lines cannot be told
    apart; across a tile they can. The tiles also see the mount's shears."""
    edge_margin_m: float = 0.002
    """Each fixture's interval is widened by this and a quarter line spacing: a line grazing a
    fixture's end may or may not return from it (beam footprint, mixed pixels)."""
    inlier_m: float = 0.004
    """In the first, robust pass a fixture agrees within its interval's half-width plus this."""
    min_measurements: int = 3
    unfixed_sigma_m: float = 0.03
    """x uncertainty (1 sigma) where the fixtures cannot fix x: the encoder's own error."""
    prior_offset_m: float = 0.10
    prior_scale: float = 0.003
    """The encoder's scale error, 1 sigma: a term the fixtures leave open keeps this doubt."""
    prior_shear: float = 0.009
    """The mount's yaw and pitch, 1 sigma (0.5 degrees: 8.7 mm per m of y or z)."""
    bound_sigmas: float = 3.0
    """Detection's along-track tolerance is this many sigmas of the fit's x uncertainty."""
    min_scatter: float = 1.0
    """The fit's covariance is scaled by how the agreeing fixtures scatter against their
    intervals (chi-square per degree of freedom), but by no less than this. 0.5 was tried
    (2026-12-22): over the 112 tuning runs (seeds 0-119) whose fit fixed x the largest |x
    error| was 2.75 sigmas (2.66 at 1.0; the bound is ``bound_sigmas`` = 3), one more change
    was found on the tuning seeds and on the evaluation seeds, and one more false anomaly came
    on an unchanged evaluation run (a tube wall, lines 5 mm apart): not kept."""


@dataclass(frozen=True)
class Measurement:
    """One fixture seen in both scans: the along-track shifts (cmp + shift = reference,
    metres) its ends allow, at its place (x_m, y_m, z_m)."""

    x_m: float
    y_m: float
    z_m: float
    lo_m: float
    hi_m: float
    margin_m: float = 0.0
    """How much of each side of [lo_m, hi_m] is safety margin, not the lines' evidence."""
    tiles: int = 1
    """Pieces of the cross-section its fixture was measured in, this one among them: they
    share the fixture's lines, so together they weigh as one fixture (:attr:`sigma_m`, and one
    vote in the consensus)."""
    fixture: int = -1
    """Which fixture of the reference it belongs to (-1: not said; then it stands alone)."""

    @property
    def sigma_m(self) -> float:
        """1-sigma error of the middle shift, as if uniform over the whole interval (margin
        included: a line misread at an end is what the margin is for), times the square root
        of ``tiles`` (the pieces of one fixture are one fixture's evidence)."""
        sigma: float = (self.hi_m - self.lo_m) / np.sqrt(12.0) * np.sqrt(self.tiles)
        return sigma

    @property
    def shift_m(self) -> float:
        return 0.5 * (self.lo_m + self.hi_m)

    @property
    def half_width_m(self) -> float:
        return 0.5 * (self.hi_m - self.lo_m)


@dataclass(frozen=True)
class AlongTrackFit:
    """The fitted along-track correction and its uncertainty.

    coefficients: (4,) offset (m), scale, shear_y, shear_z (m per m) about ``centre`` (3,);
    covariance: (4, 4). ``fixed`` False: the encoder's x was kept and ``unfixed_sigma_m`` says
    how well it is known.
    """

    coefficients: NDArray[np.float64]
    centre: NDArray[np.float64]
    covariance: NDArray[np.float64]
    fixed: bool
    n_measurements: int
    n_inliers: int
    unfixed_sigma_m: float = 0.03
    bound_sigmas: float = 3.0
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

    def sigma_x_at(self, points: NDArray[np.floating]) -> NDArray[np.float64]:
        """(N,) 1-sigma x uncertainty at points (N, 3) of the reference frame (metres)."""
        if not self.fixed:
            return np.full(len(points), self.unfixed_sigma_m)
        p = np.asarray(points, dtype=np.float64)
        g = np.column_stack([np.ones(len(p)), *(p[:, i] - self.centre[i] for i in range(3))])
        sigma: NDArray[np.float64] = np.sqrt(
            np.maximum(np.einsum("ij,jk,ik->i", g, self.covariance, g), 0.0)
        )
        return sigma

    def x_bound_at(self, points: NDArray[np.floating]) -> NDArray[np.float64]:
        """(N,) how far x may be off at points (N, 3): ``bound_sigmas`` of the uncertainty."""
        return self.bound_sigmas * self.sigma_x_at(points)


def _cell_yz(points: NDArray[np.float64], cell_m: float) -> tuple[NDArray[np.int64], ...]:
    """(N,) y and (N,) z cross-section cell indices of points (N, 3), offset by 2**20."""
    # Column by column: no strided (N, 2) temporaries, the same values.
    y = np.floor(points[:, 1] / cell_m).astype(np.int64) + (1 << 20)
    z = np.floor(points[:, 2] / cell_m).astype(np.int64) + (1 << 20)
    return y, z


def _cell_keys(points: NDArray[np.float64], cell_m: float) -> NDArray[np.int64]:
    y, z = _cell_yz(points, cell_m)
    return (y << 21) | z


_STRUCTURE_SAMPLE = 1_500_000
"""Points of each scan sampled for its structure off the background."""
_DENSE_CELLS_MAX = 16_000_000
"""Largest dense grid (cells, or cells by slabs) the cross-section helpers use instead of a sort."""


def _in_cells(cells: NDArray[np.int64], keys: NDArray[np.int64]) -> NDArray[np.bool_]:
    """``np.isin(cells, keys)`` for cell keys (N,) and a few thousand keys (K,): a dense table
    over the keys' box in the cross-section, one gather per point instead of a sort of both."""
    if len(keys) == 0 or len(cells) == 0:
        return np.zeros(len(cells), dtype=bool)
    ky, kz = keys >> 21, keys & ((1 << 21) - 1)
    y0, z0 = int(ky.min()), int(kz.min())
    ny, nz = int(ky.max()) - y0 + 1, int(kz.max()) - z0 + 1
    if ny * nz > _DENSE_CELLS_MAX:
        return np.asarray(np.isin(cells, keys))
    # One row and column of margin, which stays False: cells off the box are clipped onto it.
    table = np.zeros((ny + 2) * (nz + 2), dtype=bool)
    table[(ky - y0 + 1) * (nz + 2) + (kz - z0 + 1)] = True
    cy = np.clip((cells >> 21) - (y0 - 1), 0, ny + 1)
    cz = np.clip((cells & ((1 << 21) - 1)) - (z0 - 1), 0, nz + 1)
    return np.asarray(np.take(table, cy * (nz + 2) + cz))


def background_cells(ref: NDArray[np.float64], params: AlongTrackParams) -> NDArray[np.int64]:
    """Keys of the cross-section cells the reference fills along most of its length: the tube
    and what runs along it (walls, floor, trays, pipes). Their surfaces look the same at any
    x, so aligning them does not depend on x."""
    ref = _subsample(ref, 1_200_000, 1)
    y, z = _cell_yz(ref, params.cell_m)
    slab = np.floor((ref[:, 0] - ref[:, 0].min()) / 0.25).astype(np.int64)
    n_slabs = int(slab.max()) + 1
    need = params.background_share * n_slabs
    y0, z0 = int(y.min()), int(z.min())
    ny, nz = int(y.max()) - y0 + 1, int(z.max()) - z0 + 1
    if ny * nz * n_slabs > _DENSE_CELLS_MAX:
        cells = (y << 21) | z
        pairs = np.unique(cells * 100_000 + slab)
        ucells, per_cell = np.unique(pairs // 100_000, return_counts=True)
        return np.asarray(ucells[per_cell >= need])
    # Which slabs each cell is seen in, on a dense grid (cells in key order: y, then z).
    seen = np.zeros((ny * nz, n_slabs), dtype=bool)
    seen[(y - y0) * nz + (z - z0), slab] = True
    per_cell = seen.sum(axis=1)
    lin = np.flatnonzero((per_cell > 0) & (per_cell >= need))
    return ((lin // nz + y0) << 21) | (lin % nz + z0)


def structure_mask(
    points: NDArray[np.float64], background: NDArray[np.int64], params: AlongTrackParams
) -> NDArray[np.bool_]:
    """(N,) points off the background that are dense where they are: at least
    ``min_cell_points`` of them in their cell within 5 cm along x. The tail of a wall's noise
    reaches cells beside the wall a point at a time; a fixture's face fills its cells."""
    cells = _cell_keys(points, params.cell_m)
    idx = np.flatnonzero(~_in_cells(cells, background))
    out = np.zeros(len(points), dtype=bool)
    out[idx[_dense_in_cells(points[idx, 0], cells[idx], params)]] = True
    return out


def _dense_in_cells(
    x: NDArray[np.float64], cells: NDArray[np.int64], params: AlongTrackParams
) -> NDArray[np.intp]:
    """Positions (unordered) among points at x (K,) in cells (K,) that have at least
    ``min_cell_points`` of them in their cell within 5 cm along x."""
    if len(x) == 0:
        return np.zeros(0, dtype=np.intp)
    _, rank = np.unique(cells, return_inverse=True)
    # One sorted line: cells 10 km apart along it, x within each.
    key = rank * 1e4 + (x - x.min())
    order = np.argsort(key)
    ks = key[order]
    count = np.searchsorted(ks, ks + 0.05, side="right") - np.searchsorted(ks, ks - 0.05)
    return np.asarray(order[count >= params.min_cell_points])


def on_background(
    points: NDArray[np.float64], background: NDArray[np.int64], params: AlongTrackParams
) -> NDArray[np.bool_]:
    """(N,) whether points (N, 3) lie in the background's cross-section cells."""
    return _in_cells(_cell_keys(points, params.cell_m), background)


def _sample_index(n: int, n_max: int, seed: int) -> NDArray[np.int64] | None:
    """The rows :func:`_subsample` draws from n (None: all of them, in order)."""
    if n <= n_max:
        return None
    return np.random.default_rng(seed).integers(0, n, n_max)


_REFERENCE_SEED, _COMPARISON_SEED = 1, 2
"""The seeds of the structure samples of the reference and of the comparison."""


def structure_rows(points: NDArray[np.float64], seed: int) -> NDArray[np.float64]:
    """The rows (K, 3) of points (N, 3) that ``structure_points(points, ..., seed=seed)``
    samples (all of them up to ``_STRUCTURE_SAMPLE``), gathered in its order: what it finds
    among them is what it finds among points, with no pass over the whole scan (the sample
    is a quarter of a 6 M-point scan). Gather once, read at every step."""
    return _subsample(points, _STRUCTURE_SAMPLE, seed)


def comparison_rows(cmp: NDArray[np.float64]) -> NDArray[np.float64]:
    """:func:`structure_rows` of the comparison's points (N, 3), the rows
    :func:`comparison_structure` samples: callers at several T gather them once."""
    return structure_rows(cmp, _COMPARISON_SEED)


def _subsample(points: NDArray[np.float64], n_max: int, seed: int) -> NDArray[np.float64]:
    idx = _sample_index(len(points), n_max, seed)
    # np.take: the same rows as points[idx], gathered several times faster.
    return points if idx is None else np.take(points, idx, axis=0)


def structure_points(
    points: NDArray[np.float64],
    background: NDArray[np.int64],
    params: AlongTrackParams,
    n_max: int,
    seed: int,
    T: NDArray[np.float64] | None = None,
) -> NDArray[np.float64]:
    """``S[structure_mask(S, background, params)]`` of ``S = _subsample(apply_transform(T,
    points), n_max, seed)`` (T None: no transform), without forming S.

    Nearly every point lies on the background (99 % of a corridor), so only the cross-section
    columns of the transform are computed for all points, and the rest, sample and all, for
    the few off it. Row by row the arithmetic is the transform's, so the points are the same.
    """
    if T is None:
        y, z = _cell_yz(points, params.cell_m)
    else:
        y, z = _cell_yz_moved(points, T, params.cell_m)
    cells = (y << 21) | z
    off = ~_in_cells(cells, background)
    sample = _sample_index(len(points), n_max, seed)
    # The off-background positions of the sample, in its order, and the rows they hold.
    pos = np.flatnonzero(off if sample is None else np.take(off, sample))
    rows = pos if sample is None else np.take(sample, pos)
    moved = np.take(points, rows, axis=0)
    if T is not None:
        moved = apply_transform(T, moved)
    return moved[np.sort(_dense_in_cells(moved[:, 0], np.take(cells, rows), params))]


def _cell_yz_moved(
    points: NDArray[np.float64], T: NDArray[np.float64], cell_m: float
) -> tuple[NDArray[np.int64], ...]:
    """:func:`_cell_yz` of ``apply_transform(T, points)``, from its y and z columns alone (the
    same arithmetic, in the same blocks of rows)."""
    y = np.empty(len(points), dtype=np.int64)
    z = np.empty(len(points), dtype=np.int64)
    for start in range(0, len(points), _CHUNK):
        block = points[start : start + _CHUNK]
        bx, by, bz = block[:, 0], block[:, 1], block[:, 2]
        for i, out in ((1, y), (2, z)):
            moved = T[i, 0] * bx + T[i, 1] * by + T[i, 2] * bz + T[i, 3]
            out[start : start + _CHUNK] = np.floor(moved / cell_m).astype(np.int64) + (1 << 20)
    return y, z


def _line_positions(x: NDArray[np.float64], spacing_m: float) -> NDArray[np.float64]:
    """x of each scan line among points (K,) of one footprint: clusters of x closer than half
    a line spacing; lines of a single point and lines far from the others (strays) are
    dropped."""
    xs = np.sort(x)
    if len(xs) == 0:
        return xs
    # Each line's median, from the sorted run: its middle point, or the mean of the middle
    # two (what np.median computes, without a call per line).
    start = np.r_[0, np.flatnonzero(np.diff(xs) > 0.45 * spacing_m) + 1]
    size = np.diff(np.r_[start, len(xs)])
    start, size = start[size >= 2], size[size >= 2]
    lo, hi = xs[start + (size - 1) // 2], xs[start + size // 2]
    pos: NDArray[np.float64] = np.where(size % 2 == 1, lo, (lo + hi) / 2)
    if len(pos) < 2:
        return pos
    gap = np.diff(pos)
    nearest = np.minimum(np.r_[np.inf, gap], np.r_[gap, np.inf])
    kept: NDArray[np.float64] = pos[nearest <= 2.5 * spacing_m]
    return kept


def _run_near(
    lines: NDArray[np.float64], spacing_m: float, x0: float, x1: float
) -> NDArray[np.float64]:
    """The run of lines (consecutive within 1.6 line spacings: one fixture) that overlaps
    [x0, x1] most, or is nearest to it."""
    if len(lines) == 0:
        return lines
    runs = np.split(lines, np.flatnonzero(np.diff(lines) > 1.6 * spacing_m) + 1)

    def score(run: NDArray[np.float64]) -> tuple[float, float]:
        overlap = min(run[-1], x1) - max(run[0], x0)
        return (overlap, -abs(0.5 * (run[0] + run[-1]) - 0.5 * (x0 + x1)))

    return max(runs, key=score)


def _in_footprint(
    points_by_x: NDArray[np.float64],
    cells_yz: NDArray[np.int64],
    own: NDArray[np.int64],
    window: tuple[float, float],
) -> NDArray[np.float64]:
    """Points (sorted by x) within ``window`` along x whose cross-section cell is one of
    ``own`` (K, 2) or next to one."""
    a, b = np.searchsorted(points_by_x[:, 0], window)
    key = (cells_yz[a:b, 0] << 32) + cells_yz[a:b, 1]
    near = np.concatenate(
        [((own[:, 0] + dy) << 32) + own[:, 1] + dz for dy in (-1, 0, 1) for dz in (-1, 0, 1)]
    )
    return points_by_x[a:b][np.isin(key, near)]


@dataclass(frozen=True, eq=False)
class ReferenceFixtures:
    """The reference's side of :func:`measure_shifts`, which does not depend on the
    comparison's transform: prepared once per registration, used by every along-track step.

    background: keys of the tube's cross-section cells; R (K, 3): the dense structure off it;
    n: the number of fixtures; R_sorted, ryz: R by x and their cells; by_label, bounds: R's
    points grouped by fixture (fixture k: ``R[by_label[bounds[k]:bounds[k + 1]]]``)."""

    background: NDArray[np.int64]
    R: NDArray[np.float64]
    n: int
    R_sorted: NDArray[np.float64]
    ryz: NDArray[np.int64]
    by_label: NDArray[np.intp]
    bounds: NDArray[np.intp]


def reference_fixtures(
    ref: NDArray[np.float64], params: AlongTrackParams, reference_line_spacing_m: float
) -> ReferenceFixtures:
    """The reference's fixtures: connected voxels of its dense structure off the tube's
    constant cross-section; along x a voxel spans more than a line spacing, so that the lines
    on one fixture join into one."""
    from scipy import ndimage

    s_r = reference_line_spacing_m
    # The background of a 1.5 M-point sample of the reference (a sample of that, in fact),
    # and the sample's structure off it: the rows gathered once for both.
    rows = structure_rows(ref, _REFERENCE_SEED)
    background = background_cells(rows, params)
    R = structure_points(rows, background, params, _STRUCTURE_SAMPLE, _REFERENCE_SEED)
    if len(R) < 12:
        empty = np.zeros(0, np.intp)
        return ReferenceFixtures(background, R, 0, R, np.zeros((0, 2), np.int64), empty, empty)
    cell = params.cell_m
    v = np.floor(R / np.array([max(cell, 1.6 * s_r), cell, cell])).astype(np.int64)
    v -= v.min(axis=0)
    grid = np.zeros(tuple(int(d) for d in v.max(axis=0) + 1), dtype=bool)
    grid[v[:, 0], v[:, 1], v[:, 2]] = True
    comp, n = ndimage.label(grid, structure=np.ones((3, 3, 3), dtype=bool))
    label = comp[v[:, 0], v[:, 1], v[:, 2]] - 1
    R_sorted = R[np.argsort(R[:, 0])]
    ryz = np.floor(R_sorted[:, 1:] / cell).astype(np.int64)
    by_label = np.argsort(label, kind="stable")
    bounds = np.searchsorted(label[by_label], np.arange(n + 1))
    return ReferenceFixtures(background, R, int(n), R_sorted, ryz, by_label, bounds)


def measure_shifts(
    ref: NDArray[np.float64],
    cmp_in_ref: NDArray[np.float64],
    params: AlongTrackParams,
    *,
    reference_line_spacing_m: float,
    comparison_line_spacing_m: float,
    prepared: ReferenceFixtures | None = None,
) -> list[Measurement]:
    """Per fixture, the along-track shifts its two ends allow in both scans.

    Fixtures are connected groups of the reference's dense points off the tube's constant
    cross-section; both scans' points in the same cross-section cells near them are the same
    fixture. Each scan samples a fixture's start to within one line spacing: it lies after the
    line before the first on the fixture and at or before that first line; likewise in the
    comparison, shifted. So does its end. The shifts all four bounds allow are the
    measurement, widened by ``edge_margin_m`` and a quarter line spacing (a grazing line may or
    may not return from the fixture). ``prepared``: :func:`reference_fixtures` of ``ref``
    with these params and spacing, when the caller has it."""
    s_r, s_c = reference_line_spacing_m, comparison_line_spacing_m
    fx = prepared if prepared is not None else reference_fixtures(ref, params, s_r)
    C = comparison_structure(cmp_in_ref, fx, params)
    return shifts_of_structure(fx, C, params, s_r, s_c)


def comparison_structure(
    cmp: NDArray[np.float64],
    fixtures: ReferenceFixtures,
    params: AlongTrackParams,
    T: NDArray[np.float64] | None = None,
) -> NDArray[np.float64]:
    """(K, 3) the comparison's dense structure off the reference's background, from a sample
    of ``apply_transform(T, cmp)`` (T None: cmp as it is), in the reference frame. The same of
    ``comparison_rows(cmp)`` as of cmp (callers at several T gather those once)."""
    return structure_points(
        cmp, fixtures.background, params, _STRUCTURE_SAMPLE, _COMPARISON_SEED, T
    )


def shifts_of_structure(
    fx: ReferenceFixtures,
    C: NDArray[np.float64],
    params: AlongTrackParams,
    s_r: float,
    s_c: float,
) -> list[Measurement]:
    """:func:`measure_shifts` from the comparison's structure C (K, 3)
    (:func:`comparison_structure`) and both line spacings."""
    R, n = fx.R, fx.n
    if len(R) < 12 or len(C) < 12:
        return []
    cell = params.cell_m
    R_sorted, C_sorted = fx.R_sorted, C[np.argsort(C[:, 0])]
    ryz = fx.ryz
    cyz = np.floor(C_sorted[:, 1:] / cell).astype(np.int64)
    by_label, bounds = fx.by_label, fx.bounds
    margin = params.edge_margin_m + 0.25 * max(s_r, s_c)
    out: list[Measurement] = []
    for k in range(n):
        P = R[by_label[bounds[k] : bounds[k + 1]]]
        if len(P) < 12:
            continue
        x0, x1 = float(P[:, 0].min()), float(P[:, 0].max())
        if x1 - x0 > 2 * params.window_m:
            continue  # a tray seen end to end: no end of it within reach
        # Whole where the reference's lines on it are told apart; else in tiles from the
        # fixture's own corner, each with both scans' structure over it and a cell beyond.
        # The choice rests on the reference alone, so it is the same at every step.
        lines = _line_positions(P[:, 0], s_r)
        whole = _resolved(P[:, 0], s_r, lines)
        if not whole:
            corner = P[:, 1:].min(axis=0)
            tile = np.floor((P[:, 1:] - corner) / params.tile_m).astype(np.int64)
            keys, tile_of = np.unique(tile, axis=0, return_inverse=True)
            if len(keys) == 1:
                continue
        # Both scans' structure in the fixture's cells and their neighbours (the fit across
        # the tube is good to millimetres, not to cell boundaries), gathered alike for both.
        own = np.unique(np.floor(P[:, 1:] / cell).astype(np.int64), axis=0)
        window = (x0 - params.search_m, x1 + params.search_m)
        Pr = _in_footprint(R_sorted, ryz, own, window)
        Q = _in_footprint(C_sorted, cyz, own, window)
        if whole:
            m = _measure_piece(P, Pr, Q, s_r, s_c, margin, lines)
            if m is not None:
                out.append(replace(m, fixture=k))
            continue
        tile_of = tile_of.ravel()
        found = []
        for t, key in enumerate(keys):
            lo_yz = corner + key * params.tile_m - cell
            box = (lo_yz, lo_yz + params.tile_m + 2 * cell)
            m = _measure_piece(
                P[tile_of == t], _in_box(Pr, *box), _in_box(Q, *box), s_r, s_c, margin
            )
            if m is not None:
                found.append(m)
        out.extend(replace(m, tiles=len(found), fixture=k) for m in found)
    return _cross_sections(out, CROSS_SECTION_SPACINGS * max(s_r, s_c))


CROSS_SECTION_SPACINGS = 0.25
"""Pieces whose places along x lie within this share of the coarser line spacing of each
other are one cross-section's evidence (:func:`_cross_sections`)."""


def _cross_sections(measurements: list[Measurement], tol_m: float) -> list[Measurement]:
    """The measurements with the pieces of one cross-section joined into one fixture: those
    of one fixture, and those whose places along x lie within ``tol_m`` of one another
    (linked in a chain). Pieces at one place along x are bracketed by the same lines of both
    scans: where those lines fell is one draw for all of them, so their intervals err
    together (a frame round a corridor, cut into a fixture per face, gave a dozen intervals
    that all missed the truth by the same half line). Together they weigh, and vote, as one."""
    m = len(measurements)
    if m < 2:
        return measurements
    # Edges: each piece to the first piece of its fixture, and to its neighbour along x
    # where they lie within tol_m.
    first_of: dict[int, int] = {}
    same = [
        (i, first_of.setdefault(piece.fixture, i))
        for i, piece in enumerate(measurements)
        if piece.fixture >= 0
    ]
    order = np.argsort([piece.x_m for piece in measurements], kind="stable")
    gaps = np.diff(np.array([measurements[i].x_m for i in order]))
    near = np.flatnonzero(gaps <= tol_m)
    rows = np.r_[[a for a, _ in same], order[near]].astype(np.intp)
    cols = np.r_[[b for _, b in same], order[near + 1]].astype(np.intp)
    edges = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(m, m))
    _, label = connected_components(edges, directed=False)
    size = np.bincount(label)
    return [
        replace(piece, tiles=int(size[g]), fixture=int(g))
        for piece, g in zip(measurements, label, strict=True)
    ]


def _in_box(
    points: NDArray[np.float64], lo_yz: NDArray[np.float64], hi_yz: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Points (K, 3) whose y and z lie in [lo_yz, hi_yz)."""
    yz = points[:, 1:]
    return points[np.all((yz >= lo_yz) & (yz < hi_yz), axis=1)]


_RESOLVED = 0.7
"""A piece's lines are told apart when at least this share of those its extent along x holds
are found."""


def _resolved(
    x: NDArray[np.float64], spacing_m: float, lines: NDArray[np.float64] | None = None
) -> bool:
    """Whether the lines among points at x (K,) are told apart (``lines``: their
    :func:`_line_positions`, when the caller has them)."""
    found = _line_positions(x, spacing_m) if lines is None else lines
    extent = float(x.max() - x.min()) if len(x) else 0.0
    return bool(len(found) >= max(1.0, _RESOLVED * (extent / spacing_m + 1)))


def _measure_piece(
    P: NDArray[np.float64],
    Pr: NDArray[np.float64],
    Q: NDArray[np.float64],
    s_r: float,
    s_c: float,
    margin: float,
    lines: NDArray[np.float64] | None = None,
) -> Measurement | None:
    """The shifts one piece of a fixture allows (None: it allows no measurement): P (K, 3)
    its reference points; Pr, Q both scans' structure over it (and about it, along x);
    ``lines``: :func:`_line_positions` of P's x, when the caller has them."""
    if len(P) < 12 or len(Pr) < 12 or len(Q) < 12:
        return None
    lr = _line_positions(P[:, 0], s_r) if lines is None else lines
    if not _resolved(P[:, 0], s_r, lr):
        return None  # the lines run into one another here (see ``tile_m``)
    lc = _run_near(_line_positions(Q[:, 0], s_c), s_c, lr[0], lr[-1])
    if len(lc) < 1 or abs((lc[-1] - lc[0]) - (lr[-1] - lr[0])) > s_r + s_c:
        return None
    lo = max(lr[0] - lc[0] - s_r, lr[-1] - lc[-1] - s_c) - margin
    hi = min(lr[0] - lc[0] + s_c, lr[-1] - lc[-1] + s_r) + margin
    if not lo <= hi:
        return None  # the ends disagree: the fixture changed, or was seen differently
    c = Pr.mean(axis=0)
    return Measurement(float(0.5 * (lr[0] + lr[-1])), float(c[1]), float(c[2]), lo, hi, margin)


def fit_shifts(measurements: list[Measurement], params: AlongTrackParams) -> AlongTrackFit:
    """The shift model from the fixtures that agree (module docstring).

    A robust first pass finds the fixtures that agree (a moved one does not); the estimate is
    the weighted least-squares fit of all four terms on them, each fixture weighed by its
    interval (uniform within it), the mover's tolerances acting as Gaussian priors so that
    terms the fixtures do not resolve stay near zero and keep their doubt. The covariance is
    scaled by how the agreeing fixtures scatter against their intervals (down to
    ``min_scatter``). Counts are of
    fixtures: the pieces of one (:attr:`Measurement.tiles`) make one together."""
    vote = np.array([1.0 / m.tiles for m in measurements], dtype=np.float64)
    n = round(float(vote.sum()))
    unfixed = AlongTrackFit(
        np.zeros(4),
        np.zeros(3),
        np.zeros((4, 4)),
        False,
        n,
        0,
        params.unfixed_sigma_m,
        params.bound_sigmas,
    )
    if n < params.min_measurements or len(measurements) < params.min_measurements:
        return _note(
            unfixed,
            f"along-track: {n} fixtures seen in both scans, fewer than "
            f"{params.min_measurements}; x stays the encoder's",
        )
    pos = np.array([[m.x_m, m.y_m, m.z_m] for m in measurements])
    s = np.array([m.shift_m for m in measurements])
    # No interval counts as much tighter than the typical one: an interval comes out narrow
    # where the two scans' ends of a fixture disagree as often as where the lines fell
    # luckily (a fixture cut up differently in the two scans).
    sigma = np.array([m.sigma_m for m in measurements])
    err = np.maximum(sigma, max(_TIGHTEST * float(np.median(sigma)), 1e-3))
    centre = pos.mean(axis=0)
    X = np.column_stack([np.ones(len(pos)), pos - centre])
    prior = np.array(
        [params.prior_offset_m, params.prior_scale, params.prior_shear, params.prior_shear]
    )
    inl = _consensus(pos, measurements, vote, centre, params)
    for _ in range(3):
        if float(vote[inl].sum()) < params.min_measurements - 1e-9:
            return _note(
                unfixed,
                f"along-track: {n} fixtures seen in both scans, no {params.min_measurements} "
                "agree; x stays the encoder's",
            )
        w = 1.0 / err[inl] ** 2
        H = (X[inl] * w[:, None]).T @ X[inl] + np.diag(1.0 / prior**2)
        beta = np.linalg.solve(H, (X[inl] * w[:, None]).T @ s[inl])
        res = s - X @ beta
        again = np.abs(res) <= 3.0 * err + params.inlier_m
        if np.array_equal(again, inl):
            break
        inl = again
    dof = max(int(inl.sum()) - 1, 1)
    chi2 = float(np.sum(res[inl] ** 2 / err[inl] ** 2) / dof)
    # Fixtures that scatter more than their intervals say widen the uncertainty. Those that
    # scatter less would narrow it below ``min_scatter`` (1: not at all): an interval taken as
    # uniform over its width and margins overstates where the truth lies (on tuning seeds
    # 0-119 chi-square per degree of freedom had a median of 0.15), but a dozen fixtures
    # estimate their scatter poorly, and the pieces of one fixture agree for sharing its
    # lines alone.
    # How much the estimate rests on single fixtures adds to it (:func:`_jackknife`). (Taking
    # the wider of the two instead of their sum, the bound matched the error where intervals
    # are honest, but on the simulator's tuning runs it let more points lie beyond it.)
    cov = max(chi2, params.min_scatter) * np.linalg.inv(H) + _jackknife(
        X, s, 1.0 / err**2, inl, np.diag(1.0 / prior**2), _groups(measurements)
    )
    agreeing = round(float(vote[inl].sum()))
    fit = AlongTrackFit(
        beta, centre, cov, True, n, agreeing, params.unfixed_sigma_m, params.bound_sigmas
    )
    at_fixtures = float(np.median(fit.sigma_x_at(pos[inl])))
    note = (
        f"along-track: {agreeing} of {n} fixtures agree ({int(inl.sum())} of "
        f"{len(measurements)} pieces); offset {beta[0] * 1000:+.1f} mm, "
        f"scale {beta[1] * 1e3:+.3f} per mille, shear y {beta[2] * 1e3:+.2f}, z "
        f"{beta[3] * 1e3:+.2f} mm per m; x to {at_fixtures * 1000:.1f} mm (1 sigma) at the "
        "fixtures"
    )
    return _note(fit, note)


_TIGHTEST = 0.5
"""Least 1-sigma error of a fixture's shift, as a share of the median over the fixtures."""


def _groups(measurements: list[Measurement]) -> NDArray[np.int64]:
    """(M,) a group per fixture: measurements of one fixture share it, the rest stand alone."""
    ids = np.array([m.fixture for m in measurements], dtype=np.int64)
    alone = ids < 0
    ids[alone] = ids.max(initial=0) + 1 + np.arange(int(alone.sum()))
    return ids


def _jackknife(
    X: NDArray[np.float64],
    s: NDArray[np.float64],
    w: NDArray[np.float64],
    inl: NDArray[np.bool_],
    prior_information: NDArray[np.float64],
    groups: NDArray[np.int64],
) -> NDArray[np.float64]:
    """Delete-one-fixture jackknife covariance (4, 4) of the weighted fit (design X (M, 4),
    shifts s (M,), weights w (M,), the priors' information (4, 4)) on the inliers: how
    much the estimate rests on single fixtures. A few tight intervals that are wrong (a
    fixture cut up differently in the two scans) can carry a term the others hardly
    constrain; the fit's own covariance cannot see that, this can."""
    rows = np.flatnonzero(inl)
    ids = np.unique(groups[rows])
    g = len(ids)
    if g < 3:
        return np.zeros((4, 4))
    A = X[rows] * w[rows, None]
    H = A.T @ X[rows] + prior_information
    b_full = A.T @ s[rows]
    betas = []
    for i in ids:
        out = groups[rows] == i
        H_i = H - A[out].T @ X[rows][out]
        betas.append(np.linalg.solve(H_i, b_full - A[out].T @ s[rows][out]))
    B = np.array(betas)
    d = B - B.mean(axis=0)
    cov: NDArray[np.float64] = (g - 1) / g * (d.T @ d)
    return cov


def _note(fit: AlongTrackFit, text: str) -> AlongTrackFit:
    return AlongTrackFit(**{**fit.__dict__, "notes": (*fit.notes, text)})


def _consensus(
    pos: NDArray[np.float64],
    measurements: list[Measurement],
    vote: NDArray[np.float64],
    centre: NDArray[np.float64],
    params: AlongTrackParams,
) -> NDArray[np.bool_]:
    """Fixtures that agree with the model most of them agree with, on their middle shifts
    (within their half-widths plus ``inlier_m``). Every minimal subset of the resolvable terms
    proposes a model (at most 2000, drawn with fixed seeds beyond that). ``vote`` (M,): each
    measurement's share of its fixture's vote."""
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
    best_votes, best_err = 0.0, np.inf
    for k in range(1, len(terms) + 1):
        subsets = np.array(
            list(combinations(range(n), k))
            if comb(n, k) <= 2000
            else [np.random.default_rng(i).choice(n, k, replace=False) for i in range(2000)],
            dtype=np.intp,
        ).reshape(-1, k)
        # Every subset's model at once: (S, k, k) systems, (S, n) residuals.
        A = X[subsets][:, :, :k]
        full = np.linalg.matrix_rank(A) == k
        if not full.any():
            continue
        A, sub = A[full], subsets[full]
        beta = np.linalg.solve(A, s[sub][:, :, None])[:, :, 0]
        r = np.abs(s[None, :] - beta @ X[:, :k].T)
        agree = r <= tol[None, :]
        votes = agree.astype(np.float64) @ vote
        err = np.minimum(r / tol[None, :], 1.0).sum(axis=1)
        # The most votes, then the least error, then the first subset.
        top = votes >= votes.max() - 1e-9
        i = int(np.flatnonzero(top)[np.argmin(err[top])])
        if votes[i] > best_votes + 1e-9 or (
            abs(votes[i] - best_votes) <= 1e-9 and err[i] < best_err
        ):
            best, best_votes, best_err = agree[i], float(votes[i]), float(err[i])
    return best


def fit_along_track(
    ref: NDArray[np.float64],
    cmp_in_ref: NDArray[np.float64],
    params: AlongTrackParams,
    *,
    reference_line_spacing_m: float,
    comparison_line_spacing_m: float,
    prepared: ReferenceFixtures | None = None,
) -> AlongTrackFit:
    """Measure the fixtures' end intervals and fit the along-track correction (``prepared``:
    see :func:`measure_shifts`)."""
    found = measure_shifts(
        ref,
        cmp_in_ref,
        params,
        reference_line_spacing_m=reference_line_spacing_m,
        comparison_line_spacing_m=comparison_line_spacing_m,
        prepared=prepared,
    )
    return fit_shifts(found, params)
