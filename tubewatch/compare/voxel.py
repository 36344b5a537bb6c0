"""Voxel hashing: the one data structure behind downsampling, plane maps and change grouping.

A voxel map buckets points by ``floor(p / size)`` and keeps, per occupied voxel, the count, mean and
(optionally) the covariance. Sorting the int64 voxel keys once gives every statistic with
``np.add.reduceat``, so a 1.8M-point scan is bucketed in a few hundred milliseconds with no
per-point Python.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

_BITS = 21
_OFFSET = 1 << (_BITS - 1)
_MASK = (1 << _BITS) - 1


def voxel_coords(
    points: NDArray[np.floating], size_m: NDArray[np.float64] | float
) -> NDArray[np.int64]:
    """(N, 3) int64 voxel indices of ``points`` (N, 3) for voxel edge(s) ``size_m``."""
    return np.floor(np.asarray(points, dtype=np.float64) / size_m).astype(np.int64)


def pack_keys(coords: NDArray[np.int64]) -> NDArray[np.int64]:
    """(N,) int64 keys of voxel indices (N, 3); each index must lie within +-2**20."""
    c = coords + _OFFSET
    if c.size and (c.min() < 0 or c.max() > _MASK):
        raise ValueError("cloud too large for the voxel size: indices beyond +-2**20 voxels")
    return (c[:, 0] << (2 * _BITS)) | (c[:, 1] << _BITS) | c[:, 2]


def unpack_keys(keys: NDArray[np.int64]) -> NDArray[np.int64]:
    """Inverse of :func:`pack_keys`: (N,) keys -> (N, 3) voxel indices."""
    return (
        np.stack([(keys >> (2 * _BITS)) & _MASK, (keys >> _BITS) & _MASK, keys & _MASK], axis=1)
        - _OFFSET
    )


@dataclass(frozen=True, eq=False)
class VoxelMap:
    """Per-voxel statistics of a cloud.

    keys: (V,) sorted int64 voxel keys.  coords: (V, 3) int64 voxel indices.
    counts: (V,) points per voxel.  means: (V, 3) float64 centroids, metres.
    covariances: (V, 3, 3) float64 or None.  point_voxel: (N,) voxel index of every input point
    (empty in a scan model's plane map, which does not keep it).
    size_m: (3,) voxel edges.
    """

    keys: NDArray[np.int64]
    coords: NDArray[np.int64]
    counts: NDArray[np.int64]
    means: NDArray[np.float64]
    covariances: NDArray[np.float64] | None
    point_voxel: NDArray[np.intp]
    size_m: NDArray[np.float64]
    plane_cache: dict[tuple[int, bool, bool], Planes] = field(default_factory=dict, repr=False)
    """Planes already fitted to this map, by (min_points, pooled, line_scan): registration and
    detection share one reference map."""
    _dense: list[_DenseIndex | None] = field(default_factory=list, repr=False)
    """The dense index of :meth:`dense_index`, once built ([None]: the box is too large)."""
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)
    """Held while the dense index is built and while the caches are read or written: a scan
    model fits its planes beside registration, which may ask for the same ones."""
    _fitting: dict[tuple[int, bool, bool], threading.Lock] = field(default_factory=dict, repr=False)
    """A lock per plane fit, held while it runs: a second caller of the same fit waits for
    the first and reads its planes; other fits of the map run meanwhile."""

    def __len__(self) -> int:
        return len(self.keys)

    def lookup(self, keys: NDArray[np.int64]) -> NDArray[np.intp]:
        """Voxel index of each key, -1 where the voxel is empty."""
        idx = np.searchsorted(self.keys, keys)
        idx = np.minimum(idx, len(self.keys) - 1)
        found = self.keys[idx] == keys if len(self.keys) else np.zeros(len(keys), bool)
        return np.where(found, idx, -1)

    def dense_index(self) -> _DenseIndex | None:
        """The map's voxels in a dense box (built once; None when the box would be too large
        or the map is empty): the lookups of registration and detection then cost one gather
        instead of a binary search over the keys."""
        with self._lock:
            if not self._dense:
                self._dense.append(_DenseIndex.of(self.coords) if len(self.keys) else None)
            return self._dense[0]

    def lookup_coords(self, coords: NDArray[np.int64]) -> NDArray[np.intp]:
        """Voxel index of each voxel (N, 3) int64, -1 where empty: :meth:`lookup` of
        ``pack_keys(coords)``, through the dense index where there is one."""
        dense = self.dense_index()
        if dense is None:
            return self.lookup(pack_keys(coords))
        return dense.find(coords)


_DENSE_INDEX_CELLS_MAX = 64_000_000
"""Cells of a dense index at most (int32: 256 MB); a 120 m tube at 5 cm voxels has 15 M."""


@dataclass(frozen=True, eq=False)
class _DenseIndex:
    """Voxel index by position in a box one voxel larger on every side than the occupied one.

    lo: (3,) the box's first voxel; dims: (3,) its size in voxels; table: (prod(dims),) int32,
    the voxel's index in the map or -1. The margin is empty, so a neighbour of any occupied
    voxel lies inside, and a voxel outside the box clipped onto it finds -1 there.
    """

    lo: NDArray[np.int64]
    dims: NDArray[np.int64]
    table: NDArray[np.int32]

    @classmethod
    def of(cls, coords: NDArray[np.int64]) -> _DenseIndex | None:
        lo = coords.min(axis=0) - 1
        dims = coords.max(axis=0) - lo + 2
        if float(np.prod(dims.astype(np.float64))) > _DENSE_INDEX_CELLS_MAX:
            return None
        table = np.full(int(np.prod(dims)), -1, dtype=np.int32)
        index = cls(lo, dims, table)
        table[index.linear(coords)] = np.arange(len(coords), dtype=np.int32)
        return index

    def linear(self, coords: NDArray[np.int64]) -> NDArray[np.int64]:
        """(N,) cell of voxels (N, 3) inside the box."""
        c0, c1, c2 = (coords[:, k] - self.lo[k] for k in range(3))
        lin: NDArray[np.int64] = (c0 * self.dims[1] + c1) * self.dims[2] + c2
        return lin

    def offset(self, off: NDArray[np.int64]) -> int:
        """The cell step of a voxel step ``off`` (3,)."""
        return int((off[0] * self.dims[1] + off[1]) * self.dims[2] + off[2])

    def find(self, coords: NDArray[np.int64]) -> NDArray[np.intp]:
        """(N,) voxel index of voxels (N, 3) anywhere, -1 where empty."""
        c = [np.clip(coords[:, k] - self.lo[k], 0, self.dims[k] - 1) for k in range(3)]
        lin = (c[0] * self.dims[1] + c[1]) * self.dims[2] + c[2]
        found: NDArray[np.intp] = np.take(self.table, lin).astype(np.intp)
        return found


_DENSE_CELLS_MAX = 48_000_000


def _group(coords: list[NDArray[np.int64]]) -> tuple[NDArray[np.int64], NDArray[np.intp]]:
    """Occupied voxels (V, 3), sorted lexicographically, and each point's voxel index (N,),
    from the points' voxel indices as three columns (N,) each. The columns are used up (the
    list is emptied): the cells are formed in the first one's array.

    Where the occupied box is small enough (a tube segment at centimetre voxels is), a dense
    lookup table replaces sorting: two passes over the points and no O(N log N) step.
    """
    lo = np.array([col.min() for col in coords])
    dims = np.array([col.max() for col in coords]) - lo + 1
    n_cells = int(np.prod(dims.astype(np.float64)))
    if n_cells <= _DENSE_CELLS_MAX:
        # lin = ((c0 - lo0) * d1 + (c1 - lo1)) * d2 + (c2 - lo2), in place in one array
        # (integers: the same values in any order of operations).
        lin = coords.pop(0)
        lin -= lo[0]
        lin *= dims[1]
        lin += coords.pop(0)
        lin -= lo[1]
        lin *= dims[2]
        lin += coords.pop(0)
        lin -= lo[2]
        # Marks, not counts: a bool per cell instead of an int64 (the box has millions).
        seen = np.zeros(n_cells, dtype=bool)
        seen[lin] = True
        occupied = np.flatnonzero(seen)
        # Only occupied cells are ever read back: the table needs no filling.
        lut = np.empty(n_cells, dtype=np.intp)
        lut[occupied] = np.arange(len(occupied))
        vox = np.stack(np.unravel_index(occupied, tuple(int(d) for d in dims)), axis=1) + lo
        return vox.astype(np.int64), np.take(lut, lin)
    keys = pack_keys(np.stack(coords, axis=1))
    coords.clear()
    ukeys, inverse = np.unique(keys, return_inverse=True)
    return unpack_keys(ukeys), inverse.astype(np.intp)


_COLUMN_BLOCK = 1 << 15


def _voxel_columns(pts: NDArray[np.floating], inv: NDArray[np.floating]) -> list[NDArray[np.int64]]:
    """``floor(pts[:, k] * inv[k])`` as int64 for k = 0, 1, 2: three contiguous (N,) columns
    instead of strided (N, 3) temporaries. In blocks of rows through one small buffer, so the
    products stay in cache and no (N,) float temporary is formed (twice as fast on a 1.8 M-point
    scan); the same product, floor and cast element by element."""
    n = len(pts)
    cols = [np.empty(n, dtype=np.int64) for _ in range(3)]
    buf = np.empty(min(n, _COLUMN_BLOCK), dtype=pts.dtype)
    for start in range(0, n, _COLUMN_BLOCK):
        block = pts[start : start + _COLUMN_BLOCK]
        t = buf[: len(block)]
        for k in range(3):
            np.multiply(block[:, k], inv[k], out=t)
            np.floor(t, out=t)
            cols[k][start : start + len(block)] = t
    return cols


def build_voxel_map(
    points: NDArray[np.floating],
    size_m: float | tuple[float, float, float],
    *,
    with_covariance: bool = False,
) -> VoxelMap:
    """Bucket ``points`` (N, 3) metres into voxels of edge ``size_m`` (scalar or per axis)."""
    size = np.broadcast_to(np.asarray(size_m, dtype=np.float64), (3,)).copy()
    pts = np.asarray(points)
    if len(pts) == 0:
        empty = np.zeros((0, 3))
        return VoxelMap(
            np.zeros(0, np.int64),
            np.zeros((0, 3), np.int64),
            np.zeros(0, np.int64),
            empty,
            np.zeros((0, 3, 3)) if with_covariance else None,
            np.zeros(0, np.intp),
            size,
        )
    coords = _voxel_columns(pts, (1.0 / size).astype(pts.dtype))
    vox, point_voxel = _group(coords)  # uses the columns up: (N,) int64 each, 48 MB at 6 M
    n_vox = len(vox)
    counts = np.bincount(point_voxel, minlength=n_vox).astype(np.int64)
    # Statistics relative to each voxel's corner keep float64 sums exact enough far from 0.
    # (A float32 column is promoted exactly: the same differences as of its float64 copy.)
    # Each point's corner is its voxel's, gathered (the same product of the same integer);
    # the difference is formed in the corners' array, and kept only for the second moments.
    q: list[NDArray[np.float64]] = []
    sums = np.empty((n_vox, 3))
    for k in range(3):
        corner = np.take(vox[:, k] * size[k], point_voxel)
        qk = np.subtract(pts[:, k], corner, out=corner)
        sums[:, k] = np.bincount(point_voxel, weights=qk, minlength=n_vox)
        if with_covariance:
            q.append(qk)
    n = counts[:, None].astype(np.float64)
    local_mean = sums / n
    means = local_mean + vox * size
    covs = None
    if with_covariance:
        covs = np.empty((n_vox, 3, 3))
        prod = np.empty_like(q[0])  # one buffer for the six products
        for i in range(3):
            for j in range(i, 3):
                np.multiply(q[i], q[j], out=prod)
                m = np.bincount(point_voxel, weights=prod, minlength=n_vox) / n[:, 0]
                covs[:, i, j] = covs[:, j, i] = m - local_mean[:, i] * local_mean[:, j]
        del q
    return VoxelMap(pack_keys(vox), vox, counts, means, covs, point_voxel, size)


@dataclass(frozen=True, eq=False)
class Planes:
    """Local planes fitted to voxels.

    normals: (V, 3) unit normals.  sigma_m: (V,) std of points along the normal.
    well_defined: (V,) True where the fit had enough spread to define a plane.
    """

    normals: NDArray[np.float64]
    sigma_m: NDArray[np.float64]
    well_defined: NDArray[np.bool_]
    centres: NDArray[np.float64]
    """(V, 3) a point on each plane: the voxel's centroid, or the pooled one."""
    _trees: list[cKDTree] = field(default_factory=list, repr=False)

    def well_defined_tree(self) -> cKDTree:
        """KD-tree of the well-defined planes' centres (``centres[well_defined]``), built once:
        registration's ICP passes and its residual all search it."""
        if not self._trees:
            self._trees.append(cKDTree(self.centres[self.well_defined]))
        return self._trees[0]


_NEIGHBOURS = np.array([(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)])


def pooled_moments(
    vmap: VoxelMap,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Counts (V,), means (V, 3) and covariances (V, 3, 3) of each voxel with its 26 neighbours.

    A noisy surface lying along a voxel boundary splits between two voxels, each holding one
    side of the noise; a plane fitted to either is offset from the surface. Pooling the
    neighbourhood puts the whole noise band into every plane, so residuals are unbiased.
    """
    if vmap.covariances is None:
        raise ValueError("pooled_moments needs a voxel map built with covariances")
    n = vmap.counts.astype(np.float64)
    m, c = vmap.means, vmap.covariances
    # Per voxel and once, the sums each neighbour adds: its count, count times mean and count
    # times second moments (the upper triangle: the moments are symmetric exactly). A last
    # row of zeros stands for an empty neighbour, so every voxel adds a row for every offset
    # (adding 0.0 leaves the sums as they were) and no subset is gathered and scattered.
    sums = np.zeros((len(vmap) + 1, 10))
    sums[:-1, 0] = n
    sums[:-1, 1:4] = n[:, None] * m
    for k, (i, j) in enumerate(_UPPER):
        sums[:-1, 4 + k] = n * (c[:, i, j] + m[:, i] * m[:, j])
    acc = np.zeros((len(vmap), 10))
    dense = vmap.dense_index()
    own = dense.linear(vmap.coords) if dense is not None else None
    for off in _NEIGHBOURS:
        idx: NDArray[np.signedinteger[Any]]
        if dense is not None and own is not None:
            # Every neighbour of an occupied voxel lies in the dense box: one gather.
            idx = np.take(dense.table, own + dense.offset(off))
        else:
            idx = vmap.lookup(pack_keys(vmap.coords + off))
        acc += np.take(sums, idx, axis=0)  # index -1: the row of zeros
    cnt = acc[:, 0]
    mean = acc[:, 1:4] / cnt[:, None]
    cov = np.empty((len(vmap), 3, 3))
    for k, (i, j) in enumerate(_UPPER):
        cov[:, i, j] = cov[:, j, i] = acc[:, 4 + k] / cnt - mean[:, i] * mean[:, j]
    return cnt, mean, cov


_UPPER = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))


def fit_planes(
    vmap: VoxelMap, min_points: int = 5, *, pooled: bool = True, line_scan: bool = False
) -> Planes:
    """Plane per voxel from its covariance (smallest eigenvector).

    Voxels whose points lie on one scan line are rank-deficient (a line, not a plane); there the
    surface is taken as extruded along x (the tube's axis), so the normal is the in-plane
    perpendicular of the line direction. That is the right guess for tube walls and fixtures,
    which the scan plane cuts across.

    line_scan: the map is of a cross-section line scan (:class:`tubewatch.scan.lines.
    LineStructure`). Such a scanner never samples a surface facing along x, so a plane facing
    x is one line bending across the neighbourhood (a corner, a round wall, lines farther apart
    than the neighbourhood): its points say nothing along x. It is taken as extruded too, the
    normal the in-plane one of the points' spread in y and z. (Left as fitted, such a plane
    reads the line's own thinness as the sensor's noise and another line's x offset as
    misalignment.) A scan from a 3D scanner does see surfaces facing x: not for it.
    """
    if vmap.covariances is None:
        raise ValueError("fit_planes needs a voxel map built with covariances")
    key = (min_points, pooled, line_scan)
    with vmap._lock:
        fitting = vmap._fitting.setdefault(key, threading.Lock())
    with fitting:
        cached = vmap.plane_cache.get(key)
        if cached is None:
            cached = vmap.plane_cache[key] = _fit_planes(vmap, min_points, pooled, line_scan)
        return cached


_FACING_X = 0.9
"""|normal_x| above this: a plane facing along the tube's axis."""


def _fit_planes(vmap: VoxelMap, min_points: int, pooled: bool, line_scan: bool) -> Planes:
    assert vmap.covariances is not None
    if pooled:
        counts, centres, covs = pooled_moments(vmap)
    else:
        counts, centres, covs = vmap.counts.astype(np.float64), vmap.means, vmap.covariances
    evals, evecs = np.linalg.eigh(covs)
    normals = evecs[:, :, 0].copy()
    sigma = np.sqrt(np.maximum(evals[:, 0], 0.0))
    spread = np.sqrt(np.maximum(evals[:, 1], 0.0))
    linear = spread < 0.15 * np.sqrt(np.maximum(evals[:, 2], 1e-12))
    if linear.any():
        line_dir = evecs[linear, :, 2]
        # normal = x-axis cross line direction, i.e. in the y-z plane, perpendicular to the line.
        n = np.stack([np.zeros(linear.sum()), -line_dir[:, 2], line_dir[:, 1]], axis=1)
        norm = np.linalg.norm(n, axis=1, keepdims=True)
        ok = norm[:, 0] > 0.3
        n[ok] /= norm[ok]
        idx = np.flatnonzero(linear)
        normals[idx[ok]] = n[ok]
        # Residual spread perpendicular to the line within the scan plane.
        sigma[idx[ok]] = np.sqrt(np.maximum(evals[idx[ok], 1], 0.0))
    if line_scan:
        facing_x = np.flatnonzero(np.abs(normals[:, 0]) > _FACING_X)
        if len(facing_x):
            yz_vals, yz_vecs = np.linalg.eigh(covs[facing_x][:, 1:, 1:])
            normals[facing_x] = 0.0
            normals[facing_x, 1:] = yz_vecs[:, :, 0]
            sigma[facing_x] = np.sqrt(np.maximum(yz_vals[:, 0], 0.0))
    well = (vmap.counts >= min_points) & (np.sqrt(np.maximum(evals[:, 2], 0.0)) > 1e-4)
    well &= counts >= min_points
    return Planes(normals, sigma, well, centres)
