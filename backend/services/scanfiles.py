"""What a scan file holds, checked with the core's strict readers (or taken from a cloud
already in memory, as the stream has it)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tubewatch.io import FORMATS
from tubewatch.scan.types import PointCloud

SUPPORTED_SUFFIXES = tuple(f".{name}" for name in FORMATS)
"""Every format the core reads (E57 and XYZ/ASCII included)."""


class ScanFileError(ValueError):
    """The file is not a usable scan; the message names the problem."""


@dataclass(frozen=True)
class ScanFileInfo:
    format: str
    point_count: int
    finite_point_count: int
    fields: dict[str, Any]
    bbox_min: list[float]
    """Absolute coordinates (origin + points), metres, over the finite points."""
    bbox_max: list[float]
    viewpoint: list[float] | None = None
    """The file's PCD VIEWPOINT (tx ty tz qw qx qy qz, local frame), when it has one."""


def check_suffix(filename: str) -> str:
    """The lower-case suffix of an upload, refused unless the core reads that format."""
    suffix = Path(filename).suffix.lower()
    if suffix not in SUPPORTED_SUFFIXES:
        shown = f"{suffix!r}" if suffix else "no extension"
        raise ScanFileError(
            f"unknown point-cloud format ({shown} in filename {filename!r}): "
            f"expected one of {', '.join(SUPPORTED_SUFFIXES)}"
        )
    return suffix


def inspect_scan(path: Path) -> ScanFileInfo:
    """Read the whole file strictly; a malformed, truncated or pointless file raises."""
    from tubewatch.io import PointCloudFormatError, read_point_cloud

    suffix = check_suffix(path.name)
    if path.stat().st_size == 0:
        raise ScanFileError("the file is empty (0 bytes)")
    try:
        cloud = read_point_cloud(path)
    except PointCloudFormatError as exc:
        raise ScanFileError(f"not a valid {suffix[1:].upper()} file: {exc}") from exc
    except (ValueError, OSError, EOFError) as exc:
        raise ScanFileError(f"could not read the {suffix[1:].upper()} file: {exc}") from exc
    return describe_cloud(cloud, suffix[1:])


def describe_cloud(cloud: PointCloud, format: str) -> ScanFileInfo:
    """The facts stored with a scan; a cloud without a finite point is refused."""
    finite = cloud.finite_mask
    n_finite = int(finite.sum())
    if n_finite == 0:
        raise ScanFileError(f"the scan holds no finite points ({len(cloud)} points in the file)")
    absolute = cloud.points[finite].astype(np.float64) + cloud.origin
    fields = {
        name: {"dtype": str(values.dtype), "shape": list(values.shape[1:])}
        for name, values in cloud.fields.items()
    }
    return ScanFileInfo(
        format=format,
        point_count=len(cloud),
        finite_point_count=n_finite,
        fields=fields,
        bbox_min=[float(v) for v in absolute.min(axis=0)],
        bbox_max=[float(v) for v in absolute.max(axis=0)],
        viewpoint=None if cloud.viewpoint is None else [float(v) for v in cloud.viewpoint],
    )
