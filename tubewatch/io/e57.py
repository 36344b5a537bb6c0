"""E57 (ASTM E2807), what survey scanners export: every scan of the file, in one frame.

Read with pye57 (libE57Format): each scan's cartesian or spherical points with its pose applied,
invalid returns dropped, ``intensity`` (float32) and ``rgb`` (N, 3) uint8 kept when every scan
has them. Strict as the other readers: the scans' point counts, from the file's XML before any
point is read, are checked against ``max_points``, and whatever libE57Format refuses (a bad
signature, a page whose checksum fails, a truncated file) becomes one PointCloudFormatError.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tubewatch.io._common import LoadedCloud, PointCloudFormatError, check_point_count, localise
from tubewatch.scan.types import PointCloud

SIGNATURE = b"ASTM-E57"
"""The first 8 bytes of every E57 file."""


def read_e57(path: str | os.PathLike[str], max_points: int) -> LoadedCloud:
    """Read an E57 file into a PointCloud (see the module)."""
    where = "E57 file"  # callers name the path (an upload's is a temporary name)
    with Path(path).open("rb") as f:
        head = f.read(48)
    if len(head) < 48 or not head.startswith(SIGNATURE):
        raise PointCloudFormatError(
            f"{where} does not start with the E57 signature {SIGNATURE.decode()!r}"
            + (" (it is shorter than an E57 header)" if len(head) < 48 else "")
        )
    import pye57

    try:
        e57 = pye57.E57(str(path), mode="r")
    except Exception as err:  # libE57Format's own exceptions, with its message
        raise PointCloudFormatError(f"{where} is malformed: {_message(err)}") from None
    try:
        return _read_all(e57, max_points, where)
    finally:
        e57.close()


def _message(err: BaseException) -> str:
    text = str(err).strip() or type(err).__name__
    return text.splitlines()[0][:300]


def _read_all(e57: Any, max_points: int, where: str) -> LoadedCloud:
    try:
        count = int(e57.scan_count)
        headers = [e57.get_header(i) for i in range(count)]
        sizes = [int(h.point_count) for h in headers]
    except Exception as err:
        raise PointCloudFormatError(f"{where}: its scans cannot be read: {_message(err)}") from None
    if count == 0:
        raise PointCloudFormatError(f"{where} holds no scans")
    check_point_count(sum(sizes), max_points, where)
    has_intensity = all("intensity" in h.point_fields for h in headers)
    has_colour = all("colorRed" in h.point_fields for h in headers)
    xs, ys, zs, intensity, rgb = [], [], [], [], []
    for i in range(count):
        try:
            scan = e57.read_scan(
                i, intensity=has_intensity, colors=has_colour, ignore_missing_fields=True
            )
        except Exception as err:
            raise PointCloudFormatError(f"{where}, scan {i}: {_message(err)}") from None
        xs.append(np.asarray(scan["cartesianX"], dtype=np.float64))
        ys.append(np.asarray(scan["cartesianY"], dtype=np.float64))
        zs.append(np.asarray(scan["cartesianZ"], dtype=np.float64))
        if has_intensity:
            intensity.append(np.asarray(scan["intensity"], dtype=np.float32))
        if has_colour:
            rgb.append(_colours(scan, where, i))
    x, y, z = np.concatenate(xs), np.concatenate(ys), np.concatenate(zs)
    if len(x) == 0:
        raise PointCloudFormatError(f"{where}: every point is marked invalid")
    frame = localise([x, y, z])
    fields: dict[str, NDArray[Any]] = {}
    names = ["x", "y", "z"]
    if has_intensity:
        fields["intensity"] = np.concatenate(intensity)
        names.append("intensity")
    if has_colour:
        fields["rgb"] = np.concatenate(rgb)
        names += ["red", "green", "blue"]
    cloud = PointCloud(frame.points, fields, frame.origin, width=len(x))
    return LoadedCloud(cloud, names, "e57")


def _colours(scan: dict[str, Any], where: str, index: int) -> NDArray[np.uint8]:
    stacked = np.column_stack([scan[k] for k in ("colorRed", "colorGreen", "colorBlue")])
    if len(stacked) and (stacked.min() < 0 or stacked.max() > 255):
        raise PointCloudFormatError(
            f"{where}, scan {index}: colours outside 0..255 (only 8-bit colour is read)"
        )
    return stacked.astype(np.uint8)
