"""Free space: where a 2D scanner's rays passed, nothing stood.

Every ray of a 2D LiDAR lies in the cross-section and starts on the scanner's axis. A scan is
kept as a range image about that axis: per bin along x (``range_bin_x_m``, finer than the scan
lines) and per bin of beam angle, the count, mean range and mean x of its returns. A scan line
is a row with returns.

The test, for a query point q of scan A (angle theta, range r about B's axis, at x) against
scan B, with a tolerance tol along the ray and an along-track bound b (how far registration's x
may be off there):

    q is in B's free space  <=>  every line of B from the last at or before x - b to the first at
                                 or after x + b passed beyond r + tol in the angle window about
                                 theta (at least ``min_free_fraction`` of its returns there),
                                 and no two of those lines are farther apart than
                                 ``max_line_gap_m``.

One line alone cannot tell a new object from the end of an old one that registration placed a
little off, hence lines on both sides, over the whole along-track uncertainty. Where B's rays
stopped short of r (occlusion, a shadow that moved with an object) or B has no rays there
(range, field of view), q is not in B's free space: nothing is reported. An uncertain axis
widens the angle window: any return of B there that stopped before q vetoes, since the ray
that really passed q may be that one.

"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict


class FreeSpaceParams(BaseModel):
    """Range-image and free-space test settings; lengths in metres, angles in degrees."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    range_bin_x_m: float = 0.01
    """Bins along x; below half the line spacing they are made finer (one line a row)."""
    range_bin_angle_deg: float = 0.25
    window_angle_deg: float = 0.5
    """Half-width of the angle window about the query's direction."""
    axis_sigmas: float = 3.0
    """The window widens by this many of the axis's uncertainty, seen from the query."""
    max_line_gap_m: float = 0.10
    """Lines of B bracketing a query must lie within this of each other..."""
    gap_line_spacings: float = 1.6
    """... or within this many of B's line spacings, where B is a line scan whose lines are
    farther apart than that (the limit would otherwise rule out every query). Something
    narrower than B's line spacing along x can then stand between two of B's lines unseen:
    what such a test finds must span B's spacing along x (see ``DirectionResult``)."""
    min_free_fraction: float = 0.8
    """Share of a line's returns in the window that must pass beyond the query."""
    min_ray_returns: int = 3
    """The bracketing lines together must hold at least this many returns in the window."""


@dataclass(frozen=True, eq=False)
class RangeImage:
    """Per (x-bin, angle-bin) ray statistics of one scan about its axis.

    counts (X, A) int32; mean_range_m, mean_x_m (X, A) float32 (NaN where empty); x0_m the x of
    bin 0's start; axis_yz_m the axis the angles and ranges are about."""

    counts: NDArray[np.int32]
    mean_range_m: NDArray[np.float32]
    mean_x_m: NDArray[np.float32]
    prev_x: NDArray[np.int32]
    """(X, A) the nearest row at or before with returns in that angle bin (-1: none)."""
    next_x: NDArray[np.int32]
    """(X, A) the nearest row at or after with returns in that angle bin (X: none)."""
    x0_m: float
    bin_x_m: float
    bin_angle_rad: float
    axis_yz_m: tuple[float, float]


def polar(
    points: NDArray[np.floating], axis_yz: tuple[float, float]
) -> tuple[NDArray[np.floating], NDArray[np.floating]]:
    """Beam angle (rad, in [-pi, pi)) and in-plane range (m) of points (N, 3) about the axis."""
    dy = points[:, 1] - axis_yz[0]
    dz = points[:, 2] - axis_yz[1]
    theta = np.arctan2(dz, dy)
    # The range into dy's own array: one (N,) temporary less, the same values.
    return theta, np.hypot(dy, dz, out=dy)


def bin_x_for(line_spacing_m: float, params: FreeSpaceParams) -> float:
    """Rows along x: ``range_bin_x_m``, or finer where lines are closer than twice that."""
    return float(min(params.range_bin_x_m, max(0.4 * line_spacing_m, 0.002)))


def build_range_image(
    points: NDArray[np.floating],
    axis_yz: tuple[float, float],
    params: FreeSpaceParams,
    x0_m: float,
    x1_m: float,
    bin_x_m: float,
) -> RangeImage:
    """The range image of points (N, 3) about ``axis_yz`` over x in [x0_m, x1_m)."""
    ba = np.deg2rad(params.range_bin_angle_deg)
    n_x = int(np.ceil((x1_m - x0_m) / bin_x_m)) + 1
    n_a = int(np.ceil(2 * np.pi / ba))
    flat, rng, ok = _cells(points, axis_yz, x0_m, bin_x_m, ba, n_x, n_a)
    x = points[:, 0]
    if not ok.all():  # the pipeline's x range holds every point: no copies then
        flat, rng, x = flat[ok], rng[ok], x[ok]
    del ok
    size = n_x * n_a
    # Counts as int32 from the start (they are stored so): the quotients below are the same
    # (an int32 count converts to float64 exactly, as an int64 one does), one (X, A) int64
    # image less.
    counts = np.bincount(flat, minlength=size).astype(np.int32).reshape(n_x, n_a)
    has = counts > 0
    empty = ~has

    def mean_of(weights: NDArray[np.floating]) -> NDArray[np.float32]:
        """Per cell mean of ``weights``, NaN where empty: the float64 quotient rounded to
        float32 as it is stored (what ``astype`` rounds it to), with no float64 quotient
        image (the image is millions of cells: every full-size pass costs as much as the
        arithmetic)."""
        sums = np.bincount(flat, weights=weights, minlength=size).reshape(n_x, n_a)
        mean = np.empty((n_x, n_a), dtype=np.float32)
        with np.errstate(invalid="ignore", divide="ignore"):
            np.divide(sums, counts, out=mean)
        np.copyto(mean, np.nan, where=empty)
        return mean

    mean = mean_of(rng)
    del rng
    mean_x = mean_of(x)
    rows = np.arange(n_x, dtype=np.int32)[:, None]
    # Running max / min along x, a row at a time: np.maximum.accumulate along axis 0 walks
    # the image column by column, five times slower; the values are the same.
    prev_x = np.where(has, rows, np.int32(-1))
    for i in range(1, n_x):
        np.maximum(prev_x[i - 1], prev_x[i], out=prev_x[i])
    next_x = np.where(has, rows, np.int32(n_x))
    for i in range(n_x - 2, -1, -1):
        np.minimum(next_x[i + 1], next_x[i], out=next_x[i])
    return RangeImage(counts, mean, mean_x, prev_x, next_x, x0_m, bin_x_m, ba, axis_yz)


_CELL_BLOCK = 1 << 16


def _cells(
    points: NDArray[np.floating],
    axis_yz: tuple[float, float],
    x0_m: float,
    bin_x_m: float,
    ba: np.float64,
    n_x: int,
    n_a: int,
) -> tuple[NDArray[np.int64], NDArray[np.floating], NDArray[np.bool_]]:
    """Per point (N,): its cell ``row * n_a + angle`` of the range image, its range about the
    axis and whether its row lies in the image. A block of rows at a time: the angle's and the
    row's temporaries stay in cache, and only these three (N,) arrays are formed (four 8-byte
    temporaries of the whole scan before, 0.2 GB at 6 M points); each element is computed by
    the same expressions, in the points' dtype, as over the whole scan."""
    n = len(points)
    flat = np.empty(n, dtype=np.int64)
    rng = np.empty(n, dtype=(points[:0, 1] - axis_yz[0]).dtype)
    ok = np.empty(n, dtype=bool)
    for start in range(0, n, _CELL_BLOCK):
        block = points[start : start + _CELL_BLOCK]
        rows = slice(start, start + len(block))
        theta, rng[rows] = polar(block, axis_yz)
        theta += np.pi
        q = theta / ba  # not in place: ba is a float64 scalar, which sets the quotient's dtype
        ia = np.floor(q, out=q).astype(np.int64)
        ia %= n_a
        q = block[:, 0] - x0_m
        q /= bin_x_m
        ix = np.floor(q, out=q).astype(np.int64)
        ok[rows] = (ix >= 0) & (ix < n_x)
        # Integers: the cells of rows outside the image are dropped by the caller.
        ix *= n_a
        ix += ia
        flat[rows] = ix
    return flat, rng, ok


def _bracket_test(
    queries: NDArray[np.float64],
    tol_m: NDArray[np.float64],
    image: RangeImage,
    params: FreeSpaceParams,
    wa: NDArray[np.int64],
) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """The test with no along-track bound, fast: per angle bin of the window the nearest line
    on each side (B's lines strictly before and after the query along x)."""
    theta, rng = polar(queries, image.axis_yz_m)
    n_x, n_a = image.counts.shape
    ix = np.floor((queries[:, 0] - image.x0_m) / image.bin_x_m).astype(np.int64)
    ia = np.floor((theta + np.pi) / image.bin_angle_rad).astype(np.int64)
    inside = (ix >= 1) & (ix < n_x - 1)
    ix = np.clip(ix, 1, n_x - 2)
    gap = int(np.ceil(params.max_line_gap_m / image.bin_x_m))
    side_through = np.zeros((2, len(queries)))
    side_total = np.zeros((2, len(queries)))
    reach = np.zeros(len(queries))
    total_all = np.zeros(len(queries))
    short = np.zeros(len(queries))
    qx = queries[:, 0]
    base = _base_bins(image, params)
    beyond, short_of = rng + tol_m, rng - tol_m  # the same sums in every pass, formed once
    # The image's cells by flat index: np.take of (row * n_a + angle) reads what indexing
    # with the two arrays reads, several times faster.
    counts, mean_x = image.counts.ravel(), image.mean_x_m.ravel()
    mean_range = image.mean_range_m.ravel()
    prev_x, next_x = image.prev_x.ravel(), image.next_x.ravel()
    row = ix * n_a
    # (Where c is 0 a line's returns add +0.0 whatever its range says: c where the range
    # passes, else 0.0, is c's share without testing c > 0 first.)
    for da in range(-int(wa.max()), int(wa.max()) + 1):
        use = (np.abs(da) <= wa) & inside
        core = abs(da) <= base
        ja = (ia + da) % n_a
        here = row + ja
        # A line in the query's own row is on whichever side its mean x says.
        own = np.take(counts, here) > 0
        own_x = np.take(mean_x, here)
        left = np.where(own & (own_x <= qx), ix, np.take(prev_x, here - n_a))
        right = np.where(own & (own_x > qx), ix, np.take(next_x, here + n_a))
        # Where the query is inside (use), ix lies in [1, n_x - 2] and prev_x (next_x) of the
        # row before (after) it in [-1, ix - 1] ([ix + 1, n_x]): only left can fall off the
        # start, only right off the end, and |jx - ix| is ix - left or right - ix. The same
        # tests as the two-sided ones, with half the comparisons.
        for side, jx in enumerate((left, right)):
            if side == 0:
                valid = use & (jx >= 0) & (ix - jx <= gap)
            else:
                valid = use & (jx < n_x) & (jx - ix <= gap)
            cell = np.clip(jx, 0, n_x - 1) * n_a + ja
            c = np.where(valid, np.take(counts, cell), 0).astype(np.float64)
            m = np.take(mean_range, cell).astype(np.float64)
            if not core:
                # Beyond the base window, where only the axis's uncertainty reaches: any
                # surface there may be the one this ray would have met.
                short += np.where(m <= beyond, c, 0.0)
                continue
            side_total[side] += c
            side_through[side] += np.where(m > beyond, c, 0.0)
            reach += np.where(m > short_of, c, 0.0)
            total_all += c
    enough = (side_total >= params.min_ray_returns).all(axis=0)
    frac = (side_through >= params.min_free_fraction * np.maximum(side_total, 1)).all(axis=0)
    visible = enough & (reach >= 0.5 * np.maximum(total_all, 1))
    return np.asarray(enough & frac & (short == 0)), np.asarray(visible)


def _base_bins(image: RangeImage, params: FreeSpaceParams) -> int:
    return max(1, int(round(np.deg2rad(params.window_angle_deg) / image.bin_angle_rad)))


@dataclass(frozen=True, eq=False)
class _Rows:
    """B's lines near each query: per query (Q) and row offset (2J + 1) whether a line is there,
    where it is along x, and whether its rays passed beyond / reached the query."""

    line: NDArray[np.bool_]
    x_m: NDArray[np.float64]
    free: NDArray[np.bool_]
    total: NDArray[np.float64]
    reach: NDArray[np.float64]


def _rows(
    queries: NDArray[np.float64],
    tol_m: NDArray[np.float64],
    image: RangeImage,
    params: FreeSpaceParams,
    reach_rows: int,
    extra_window_rad: NDArray[np.float64] | None,
) -> _Rows:
    theta, rng = polar(queries, image.axis_yz_m)
    n_x, n_a = image.counts.shape
    ix = np.floor((queries[:, 0] - image.x0_m) / image.bin_x_m).astype(np.int64)
    ia = np.floor((theta + np.pi) / image.bin_angle_rad).astype(np.int64)
    wa = _window_bins(queries, image, params, extra_window_rad)
    w_max = int(wa.max()) if len(queries) else 1
    q, J = len(queries), reach_rows
    total = np.zeros((q, 2 * J + 1))
    through = np.zeros((q, 2 * J + 1))
    reach = np.zeros((q, 2 * J + 1))
    xsum = np.zeros((q, 2 * J + 1))
    short = np.zeros((q, 2 * J + 1))
    base = _base_bins(image, params)
    beyond, short_of = rng + tol_m, rng - tol_m  # the same sums in every pass, formed once
    # Cells by flat index and np.take, as in _bracket_test; a line's returns add +0.0 where
    # c is 0 whatever its range says (no c > 0 test needed).
    counts, mean_x = image.counts.ravel(), image.mean_x_m.ravel()
    mean_range = image.mean_range_m.ravel()
    for da in range(-w_max, w_max + 1):
        use = np.abs(da) <= wa
        core = abs(da) <= base
        ja = (ia + da) % n_a
        for k, dj in enumerate(range(-J, J + 1)):
            jx = ix + dj
            ok = use & (jx >= 0) & (jx < n_x)
            cell = np.clip(jx, 0, n_x - 1) * n_a + ja
            c = np.where(ok, np.take(counts, cell), 0).astype(np.float64)
            if not c.any():
                continue
            m = np.take(mean_range, cell).astype(np.float64)
            if not core:
                short[:, k] += np.where(m <= beyond, c, 0.0)
                continue
            mx = np.nan_to_num(np.take(mean_x, cell).astype(np.float64))
            total[:, k] += c
            through[:, k] += np.where(m > beyond, c, 0.0)
            reach[:, k] += np.where(m > short_of, c, 0.0)
            xsum[:, k] += c * mx
    line = total >= 1
    with np.errstate(invalid="ignore", divide="ignore"):
        x = np.where(line, xsum / total, np.nan)
        free = line & (through >= params.min_free_fraction * total) & (short == 0)
    return _Rows(line, x, free, total, reach)


def free_space_test(
    queries: NDArray[np.float64],
    tol_m: NDArray[np.float64],
    bound_m: NDArray[np.float64] | float,
    image: RangeImage,
    params: FreeSpaceParams,
    *,
    extra_window_rad: NDArray[np.float64] | None = None,
) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """(in_free_space, visible) per query (Q, 3) against B's image (module docstring).

    tol_m (Q,): the tolerance along the ray; bound_m (Q,) or scalar: the along-track bound;
    extra_window_rad (Q,): widening of the angle window (the axis's uncertainty). visible: B
    had a line on each side whose rays reached the query (occlusion-free)."""
    q = len(queries)
    bound = np.broadcast_to(np.asarray(bound_m, dtype=np.float64), (q,))
    if q == 0:
        return np.zeros(0, bool), np.zeros(0, bool)
    wa = _window_bins(queries, image, params, extra_window_rad)
    # Fast first: the bracketing lines alone; what passes is tested over its whole bound.
    # In blocks of queries: each query's test is its own, and the dozen (Q,) temporaries of
    # a whole 6 M-point scan's patches held 0.2-0.3 GB at once.
    changed = np.empty(q, dtype=bool)
    visible = np.empty(q, dtype=bool)
    for start in range(0, q, _QUERY_BLOCK):
        block = slice(start, start + _QUERY_BLOCK)
        changed[block], visible[block] = _bracket_test(
            queries[block], tol_m[block], image, params, wa[block]
        )
    cand = np.flatnonzero(changed)
    if len(cand):
        sub = None if extra_window_rad is None else np.broadcast_to(extra_window_rad, (q,))[cand]
        changed[cand] = _spanning_test(queries[cand], tol_m[cand], bound[cand], image, params, sub)
    return changed, visible


_QUERY_BLOCK = 1 << 18


def next_line_x(
    queries: NDArray[np.float64], image: RangeImage, params: FreeSpaceParams
) -> NDArray[np.float64]:
    """(Q,) the x of B's first line beyond each query's x (Q, 3) along +x, nearest over the
    base angle window about the query's direction; NaN where B has none."""
    theta, _ = polar(queries, image.axis_yz_m)
    n_x, n_a = image.counts.shape
    qx = queries[:, 0]
    ix = np.clip(np.floor((qx - image.x0_m) / image.bin_x_m).astype(np.int64), 0, n_x - 1)
    ia = np.floor((theta + np.pi) / image.bin_angle_rad).astype(np.int64)
    counts, mean_x = image.counts.ravel(), image.mean_x_m.ravel()
    next_x = image.next_x.ravel()
    after = np.minimum(ix + 1, n_x - 1)
    best = np.full(len(queries), np.nan)
    base = _base_bins(image, params)
    for da in range(-base, base + 1):
        ja = (ia + da) % n_a
        here = ix * n_a + ja
        own = (np.take(counts, here) > 0) & (np.take(mean_x, here) > qx)
        row = np.where(own, ix, np.take(next_x, after * n_a + ja))
        row = np.where(own | (ix + 1 < n_x), row, n_x)
        valid = row < n_x
        x = np.where(valid, np.take(mean_x, np.minimum(row, n_x - 1) * n_a + ja), np.nan)
        best = np.fmin(best, x)
    return best


def _window_bins(
    queries: NDArray[np.float64],
    image: RangeImage,
    params: FreeSpaceParams,
    extra_window_rad: NDArray[np.float64] | None,
) -> NDArray[np.int64]:
    half = np.deg2rad(params.window_angle_deg) + (
        0.0 if extra_window_rad is None else extra_window_rad
    )
    wa = np.maximum(1, np.rint(half / image.bin_angle_rad)).astype(np.int64)
    return np.asarray(np.broadcast_to(wa, (len(queries),)))


def _spanning_test(
    queries: NDArray[np.float64],
    tol_m: NDArray[np.float64],
    bound: NDArray[np.float64],
    image: RangeImage,
    params: FreeSpaceParams,
    extra_window_rad: NDArray[np.float64] | None,
) -> NDArray[np.bool_]:
    """Every line of B over [x - bound, x + bound] and the one beyond each end passed beyond."""
    J = int(np.ceil((float(bound.max()) + params.max_line_gap_m) / image.bin_x_m)) + 1
    rows = _rows(queries, tol_m, image, params, J, extra_window_rad)
    x = queries[:, 0][:, None]
    xs = rows.x_m
    b = bound[:, None]
    lo_side = rows.line & (xs <= x - b)
    hi_side = rows.line & (xs >= x + b)
    # The last line at or before x - b and the first at or after x + b.
    cols = np.arange(2 * J + 1)[None, :]
    first_lo = np.where(lo_side, cols, -1).max(axis=1)
    last_hi = np.where(hi_side, cols, 2 * J + 1).min(axis=1)
    found = (first_lo >= 0) & (last_hi <= 2 * J)
    # The bracketing lines must hold enough returns between them to vouch for free space.
    sel = np.arange(len(queries))
    enough = (
        rows.total[sel, np.clip(first_lo, 0, 2 * J)] + rows.total[sel, np.clip(last_hi, 0, 2 * J)]
    ) >= params.min_ray_returns
    found &= enough
    span = found[:, None] & (cols >= first_lo[:, None]) & (cols <= last_hi[:, None])
    in_span = span & rows.line
    all_free = ~np.any(in_span & ~rows.free, axis=1)
    # No gap between consecutive lines of the span wider than the limit.
    xs_span = np.where(in_span, xs, np.nan)
    order = np.sort(xs_span, axis=1)
    with np.errstate(invalid="ignore"):
        gaps = np.diff(order, axis=1)
    widest = np.nanmax(np.where(np.isfinite(gaps), gaps, -np.inf), axis=1)
    return np.asarray(found & all_free & (widest <= params.max_line_gap_m))
