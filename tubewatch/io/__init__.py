"""Point-cloud files: PCD, PLY, LAS/LAZ, NPZ, and E57 and XYZ/ASCII input (the only place in
the core that touches files).

Every reader returns a :class:`~tubewatch.scan.types.PointCloud` with float32 points local to a
float64 origin chosen so float32 keeps millimetres, and every malformed input raises
:class:`PointCloudFormatError` with a message naming the problem, before anything big is
allocated. Writers go through a temporary file, so a failed write leaves an existing file as it was.

    cloud = read_point_cloud("scan.pcd")
    write_point_cloud("scan.ply", cloud)
    print(describe("scan.pcd"))
"""

from __future__ import annotations

import os
from pathlib import Path

from tubewatch.io._common import (
    DEFAULT_MAX_POINTS,
    HEADER_LIMIT_BYTES,
    LoadedCloud,
    PointCloudFormatError,
)
from tubewatch.io.info import CloudInfo, describe_cloud, summarise
from tubewatch.scan.types import PointCloud

FORMATS: tuple[str, ...] = ("pcd", "ply", "las", "laz", "npz", "e57", "xyz", "txt", "asc", "csv")
"""Every format (and suffix) read; xyz, txt, asc and csv are the same ASCII reader."""
READ_ONLY: tuple[str, ...] = ("e57", "xyz", "txt", "asc", "csv")
"""Formats read but not written (write PLY, PCD or LAS for the field's tools instead)."""

__all__ = [
    "DEFAULT_MAX_POINTS",
    "FORMATS",
    "HEADER_LIMIT_BYTES",
    "CloudInfo",
    "PointCloudFormatError",
    "describe",
    "read_point_cloud",
    "write_point_cloud",
]


def _format_of(path: Path, format: str | None) -> str:
    if format is not None:
        name = format.lower().lstrip(".")
        if name not in FORMATS:
            raise PointCloudFormatError(
                f"unknown point-cloud format {format!r}; expected one of {', '.join(FORMATS)}"
            )
        return name
    suffix = path.suffix.lower().lstrip(".")
    if suffix not in FORMATS:
        raise PointCloudFormatError(
            f"cannot tell the format of {path.name!r} from its suffix; expected one of "
            f".{', .'.join(FORMATS)} (or name it: --format on the command line, format= in "
            "Python)"
        )
    return suffix


def _load(path: str | os.PathLike[str], max_points: int, format: str | None) -> LoadedCloud:
    from tubewatch.io import e57, las, npz, pcd, ply, xyz

    if max_points < 0:
        raise ValueError(f"max_points must be >= 0, got {max_points}")
    kind = _format_of(Path(path), format)
    if kind == "pcd":
        return pcd.read_pcd(path, max_points)
    if kind == "ply":
        return ply.read_ply(path, max_points)
    if kind in ("las", "laz"):
        return las.read_las(path, max_points, compressed=kind == "laz")
    if kind == "e57":
        return e57.read_e57(path, max_points)
    if kind in xyz.SUFFIXES:
        return xyz.read_xyz(path, max_points)
    return npz.read_npz(path, max_points)


def read_point_cloud(
    path: str | os.PathLike[str],
    *,
    max_points: int = DEFAULT_MAX_POINTS,
    format: str | None = None,
) -> PointCloud:
    """Read a point cloud from a .pcd, .ply, .las, .laz, .npz, .e57 or XYZ/ASCII file
    (.xyz, .txt, .asc, .csv).

    path: the file; its suffix picks the format unless ``format`` is given.
    max_points: files claiming more points are refused before any allocation.
    Returns a PointCloud: points (N, 3) float32 metres local to ``origin`` (3,) float64;
    fields keyed by the file's names (PCD/PLY packed colours -> "rgb" (N, 3) uint8);
    width/height of organised PCD clouds kept, NaN points included.
    Raises PointCloudFormatError for any malformed input; OSError if the file cannot be read.
    """
    return _load(path, max_points, format).cloud


def write_point_cloud(
    path: str | os.PathLike[str],
    cloud: PointCloud,
    *,
    format: str | None = None,
    pcd_data: str = "binary",
) -> None:
    """Write ``cloud`` to a .pcd, .ply, .las, .laz or .npz file.

    pcd_data: DATA kind of a PCD file, "binary", "ascii" or "binary_compressed".
    A cloud a format cannot hold (e.g. NaN points or float intensity in LAS) raises
    PointCloudFormatError before anything is written.
    """
    from tubewatch.io import las, npz, pcd, ply

    if not isinstance(cloud, PointCloud):
        raise TypeError(f"cloud must be a PointCloud, got {type(cloud).__name__}")
    kind = _format_of(Path(path), format)
    if kind in READ_ONLY:
        raise PointCloudFormatError(
            f"{kind} is read, not written: write .ply, .pcd, .las or .laz for other tools"
        )
    if kind == "pcd":
        pcd.write_pcd(path, cloud, pcd_data)
    elif kind == "ply":
        ply.write_ply(path, cloud)
    elif kind in ("las", "laz"):
        las.write_las(path, cloud, compressed=kind == "laz")
    else:
        npz.write_npz(path, cloud)


def describe(
    path_or_cloud: str | os.PathLike[str] | PointCloud,
    *,
    max_points: int = DEFAULT_MAX_POINTS,
    format: str | None = None,
) -> CloudInfo:
    """Summarise a point-cloud file (field names as the file spells them) or a cloud in memory."""
    if isinstance(path_or_cloud, PointCloud):
        return describe_cloud(path_or_cloud)
    loaded = _load(path_or_cloud, max_points, format)
    return summarise(loaded.cloud, loaded.file_fields, loaded.format)
