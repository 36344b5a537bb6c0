"""Data types shared by every stage of the core.

Frames and units: metres, seconds, radians. The tube frame is right-handed with x along the
tube (chainage), y across and z up, as in the seed paper (Section 3.3). Point coordinates are
kept *local* (float32 loses millimetres far from the origin); ``origin`` places them.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from concurrent.futures import Executor, Future
from dataclasses import dataclass, field
from typing import Annotated, ParamSpec, TypeVar

import numpy as np
from numpy.typing import NDArray
from pydantic import AfterValidator

ProgressFn = Callable[[float, str], None]
"""``on_progress(fraction, stage)``: fraction in [0, 1], stage a short name."""


def no_progress(fraction: float, stage: str) -> None:
    """The do-nothing progress callback (tests and library callers pass nothing)."""


_P = ParamSpec("_P")
_T = TypeVar("_T")


def run_beside(
    side: Executor | None, fn: Callable[_P, _T], *args: _P.args, **kwargs: _P.kwargs
) -> Future[_T]:
    """``fn(*args, **kwargs)`` on the executor ``side`` (a second thread for work that needs
    nothing of the steps beside it), or here and now when there is none: either way the same
    computation, whose result the returned future holds."""
    if side is not None:
        return side.submit(fn, *args, **kwargs)
    done: Future[_T] = Future()
    done.set_result(fn(*args, **kwargs))
    return done


Matrix4 = tuple[
    tuple[float, float, float, float],
    tuple[float, float, float, float],
    tuple[float, float, float, float],
    tuple[float, float, float, float],
]
"""A 4x4 homogeneous transform, row-major (nested lists in JSON)."""

IDENTITY_4X4: Matrix4 = (
    (1.0, 0.0, 0.0, 0.0),
    (0.0, 1.0, 0.0, 0.0),
    (0.0, 0.0, 1.0, 0.0),
    (0.0, 0.0, 0.0, 1.0),
)


def check_rigid(value: Matrix4) -> Matrix4:
    """``value`` when it is a rigid transform (finite, last row 0 0 0 1, proper rotation)."""
    T = np.asarray(value, dtype=np.float64)
    if not np.all(np.isfinite(T)):
        raise ValueError("the 4x4 matrix has non-finite entries")
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
        raise ValueError(f"the 4x4 matrix's last row must be [0, 0, 0, 1], got {T[3].tolist()}")
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise ValueError("the 4x4 matrix's rotation is not proper (orthonormal with det +1)")
    return value


RigidMatrix4 = Annotated[Matrix4, AfterValidator(check_rigid)]
"""A :data:`Matrix4` that pydantic checks with :func:`check_rigid` (mounts, run headers)."""

Vector3 = tuple[float, float, float]
"""A point or extent (x, y, z), metres, as results and JSON hold it."""


def finite_rows(points: NDArray[np.floating]) -> NDArray[np.bool_]:
    """(N,) True where all three coordinates of points (N, 3) are finite (column by column:
    numpy reduces rows of three several times slower)."""
    if points.ndim != 2 or points.shape[1] != 3:
        return np.asarray(np.isfinite(points).all(axis=1))
    return np.asarray(
        np.isfinite(points[:, 0]) & np.isfinite(points[:, 1]) & np.isfinite(points[:, 2])
    )


def as_vector3(v: NDArray[np.floating]) -> Vector3:
    """The (3,) array ``v`` as a :data:`Vector3` of Python floats."""
    return (float(v[0]), float(v[1]), float(v[2]))


@dataclass(frozen=True, eq=False)
class PointCloud:
    """A point cloud with optional per-point fields.

    points: shape (N, 3), float32, metres, local frame; absolute = origin + points.
    fields: extra per-point arrays keyed by name, each of length N
        (e.g. "intensity" (N,), "rgb" (N, 3) uint8, "normal" (N, 3), "timestamp" (N,)).
    origin: shape (3,), float64, metres; where the local frame's zero lies.
    width, height: organised clouds have height > 1 and width * height == N, with NaN
        for missing returns; unorganised clouds have height 1.
    viewpoint: (7,) float64 or None: the sensor pose as a PCD VIEWPOINT (tx ty tz qw qx qy qz),
        translation in the local frame; None when the source had none.
    """

    points: NDArray[np.float32]
    fields: Mapping[str, NDArray[np.generic]] = field(default_factory=dict)
    origin: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))
    width: int = 0
    height: int = 1
    viewpoint: NDArray[np.float64] | None = None

    def __post_init__(self) -> None:
        pts = np.asarray(self.points)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"points must have shape (N, 3), got {pts.shape}")
        if pts.dtype != np.float32:
            pts = pts.astype(np.float32)
        object.__setattr__(self, "points", pts)
        object.__setattr__(self, "origin", np.asarray(self.origin, dtype=np.float64).reshape(3))
        for name, values in self.fields.items():
            if len(values) != len(pts):
                raise ValueError(f"field {name!r} has {len(values)} values for {len(pts)} points")
        if self.width == 0:
            object.__setattr__(self, "width", len(pts) // max(self.height, 1))
        if self.viewpoint is not None:
            vp = np.asarray(self.viewpoint, dtype=np.float64)
            if vp.shape != (7,) or not np.all(np.isfinite(vp)):
                raise ValueError(f"viewpoint must be 7 finite numbers, got {vp.tolist()}")
            object.__setattr__(self, "viewpoint", vp)

    def __len__(self) -> int:
        return len(self.points)

    @property
    def finite_mask(self) -> NDArray[np.bool_]:
        """(N,) True where all three coordinates are finite."""
        return finite_rows(self.points)

    def select(self, mask_or_index: NDArray[np.bool_] | NDArray[np.integer]) -> PointCloud:
        """A new unorganised cloud of the selected points, fields carried along."""
        pts = self.points[mask_or_index]
        fields = {k: v[mask_or_index] for k, v in self.fields.items()}
        return PointCloud(
            pts, fields, self.origin.copy(), width=len(pts), height=1, viewpoint=self.viewpoint
        )

    def finite(self) -> PointCloud:
        """The cloud without NaN / inf points (organisation is lost); itself if all are finite."""
        mask = self.finite_mask
        if mask.all() and self.height == 1:
            return self
        return self.select(mask)

    def absolute(self) -> NDArray[np.float64]:
        """(N, 3) float64 coordinates in the global frame."""
        return self.points.astype(np.float64) + self.origin


@dataclass(frozen=True, eq=False)
class ScanLine:
    """One rotation of the 2D LiDAR (the ROS LaserScan, reduced to what we use).

    timestamp_s: time of the first beam, seconds.
    angle_min_rad, angle_increment_rad: beam i points at angle_min + i * angle_increment,
        measured in the scan plane from the sensor's +y axis towards +z.
    ranges_m: shape (K,), float32; NaN / inf / out-of-range values are dropped on assembly.
    intensities: shape (K,) or None.
    time_increment_s: time between beams; None means 1 / the sensor's pulse rate.
    """

    timestamp_s: float
    angle_min_rad: float
    angle_increment_rad: float
    ranges_m: NDArray[np.float32]
    intensities: NDArray[np.float32] | None = None
    time_increment_s: float | None = None


@dataclass(frozen=True, eq=False)
class Odometry:
    """Odometry samples of the mover, sorted by time.

    timestamps_s: shape (M,).
    chainage_m: shape (M,), float64; distance along the tube from the wheel encoder.
    attitude_wxyz: shape (M, 4) unit quaternions from the IMU (body to tube frame), or None
        for a level mover.
    """

    timestamps_s: NDArray[np.float64]
    chainage_m: NDArray[np.float64]
    attitude_wxyz: NDArray[np.float64] | None = None
