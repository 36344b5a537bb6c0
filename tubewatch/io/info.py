"""``describe``: what a point-cloud file or cloud holds, for ``tubewatch info FILE``."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TypedDict

import numpy as np

from tubewatch.scan.types import PointCloud, Vector3, as_vector3


class CloudInfoJSON(TypedDict):
    """``tubewatch info --json``: :meth:`CloudInfo.to_dict`."""

    points: int
    finite_points: int
    fields: list[str]
    bbox_min: list[float] | None
    bbox_max: list[float] | None


@dataclass(frozen=True)
class CloudInfo:
    """A summary of a cloud.

    points, finite_points: counts (finite = all three coordinates finite).
    fields: field names as the file spells them, x y z first (for a cloud in memory:
        x y z and the cloud's field names).
    bbox_min, bbox_max: (x, y, z) metres, absolute (origin + points), over finite points;
        None when there are none.
    format: "pcd", "ply", "las", "laz", "npz", or None for a cloud in memory.
    """

    points: int
    finite_points: int
    fields: list[str]
    bbox_min: Vector3 | None
    bbox_max: Vector3 | None
    format: str | None = None

    def to_dict(self) -> CloudInfoJSON:
        """Exactly {"points", "finite_points", "fields", "bbox_min", "bbox_max"}, JSON-ready."""
        return {
            "points": self.points,
            "finite_points": self.finite_points,
            "fields": list(self.fields),
            "bbox_min": None if self.bbox_min is None else list(self.bbox_min),
            "bbox_max": None if self.bbox_max is None else list(self.bbox_max),
        }

    def __str__(self) -> str:
        def triple(v: Vector3 | None) -> str:
            return "-" if v is None else "  ".join(f"{c:.4f}" for c in v) + " m"

        lines = [
            f"format         {self.format or 'in memory'}",
            f"points         {self.points}",
            f"finite points  {self.finite_points}",
            f"fields         {' '.join(self.fields)}",
            f"bbox min       {triple(self.bbox_min)}",
            f"bbox max       {triple(self.bbox_max)}",
        ]
        return "\n".join(lines)


def summarise(cloud: PointCloud, fields: list[str], format: str | None) -> CloudInfo:
    """CloudInfo of ``cloud`` with the given field names and format."""
    mask = cloud.finite_mask
    finite = int(mask.sum())
    lo: Vector3 | None = None
    hi: Vector3 | None = None
    if finite:
        absolute = cloud.points[mask].astype(np.float64) + cloud.origin
        lo, hi = as_vector3(absolute.min(axis=0)), as_vector3(absolute.max(axis=0))
    return CloudInfo(len(cloud), finite, list(fields), lo, hi, format)


def describe_cloud(cloud: PointCloud) -> CloudInfo:
    """CloudInfo of a cloud in memory."""
    return summarise(cloud, ["x", "y", "z", *cloud.fields], None)
