"""LAS and LAZ files through laspy (LAZ with the lazrs backend).

Read: x, y, z (scaled integers; the local origin is the header offsets when they keep
float32 precision, else the rounded bounding-box centre), ``intensity`` (uint16), colour as
``rgb`` (N, 3) uint8 when the point format has it, and any extra-bytes dimensions under their
own names. Other standard dimensions (classification, return number, GPS time) are not read.

Write: scale 0.0001 m, offsets = the cloud's origin, LAS 1.2 point format 0 (2 with colour);
``intensity`` must be integers 0..65535 (LAS stores uint16); other fields become extra-bytes
dimensions of their own dtype ((N, K) for K <= 3).
"""

from __future__ import annotations

import os
import struct
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
from numpy.typing import NDArray

from tubewatch.io._common import (
    LoadedCloud,
    PointCloudFormatError,
    atomic_write,
    check_field_names,
    check_numeric_fields,
    check_point_count,
    check_rgb_field,
    localise,
)
from tubewatch.scan.types import PointCloud

SCALE_M = 0.0001
_INT32 = np.iinfo(np.int32)
_VLR_HEADER_BYTES = 54
_EVLR_HEADER_BYTES = 60
_LAZ_CHUNK_LIMIT = 1_000_000  # laszip writes 50,000


def _check_header(path: str | os.PathLike[str], kind: str, file_size: int, max_points: int) -> None:
    """Check the counts laspy and lazrs would loop over or allocate for, before they do.

    A damaged VLR count would keep laspy reading for minutes, and a damaged LAZ chunk count
    makes lazrs ask for tens of gigabytes, which aborts the process: neither may reach them.
    """
    with open(path, "rb") as f:
        head = f.read(375)
        if len(head) < 227 or head[:4] != b"LASF":
            return  # laspy names these problems itself
        (header_size,) = struct.unpack_from("<H", head, 94)
        offset_to_points, vlrs = struct.unpack_from("<II", head, 96)
        if not header_size <= offset_to_points <= file_size:
            raise PointCloudFormatError(
                f"{kind} header: point data offset {offset_to_points} is outside "
                f"{header_size}..{file_size} (the header size and the file size)"
            )
        room = offset_to_points - header_size
        if vlrs * _VLR_HEADER_BYTES > room:
            raise PointCloudFormatError(
                f"{kind} header: {vlrs} VLRs cannot fit in the {room} bytes before the point data"
            )
        (count,) = struct.unpack_from("<I", head, 107)
        version = (head[24], head[25])
        if version >= (1, 4) and header_size >= 375 and len(head) >= 375:
            start, evlrs = struct.unpack_from("<QI", head, 235)
            if evlrs and (start > file_size or evlrs * _EVLR_HEADER_BYTES > file_size - start):
                raise PointCloudFormatError(
                    f"{kind} header: {evlrs} extended VLRs cannot fit after byte {start} of "
                    f"{file_size}"
                )
            count = max(count, struct.unpack_from("<Q", head, 247)[0])
        check_point_count(count, max_points, f"{kind} header")
        if not head[104] & 0xC0:
            return  # not compressed
        _check_laszip_chunk_size(f, header_size, vlrs, offset_to_points, count, kind)
        # LAZ: the point data starts with the offset of the chunk table, which starts with
        # its version and the number of chunks; a chunk holds at least one point and one byte.
        f.seek(offset_to_points)
        raw = f.read(8)
        if len(raw) < 8:
            raise PointCloudFormatError(f"{kind} data truncated before the chunk table offset")
        (table,) = struct.unpack("<q", raw)
        if table == -1:
            return  # no table: lazrs reads the chunks in sequence
        if not offset_to_points + 8 <= table <= file_size - 8:
            raise PointCloudFormatError(
                f"{kind} chunk table offset {table} is outside the file ({file_size} bytes)"
            )
        f.seek(table)
        _version, chunks = struct.unpack("<II", f.read(8))
        if chunks > min(count + 1, file_size):
            raise PointCloudFormatError(
                f"{kind} chunk table claims {chunks} chunks for {count} points in {file_size} bytes"
            )


def _check_laszip_chunk_size(
    f: BinaryIO, header_size: int, vlrs: int, end: int, count: int, kind: str
) -> None:
    """lazrs allocates a whole chunk of points up front: refuse absurd chunk sizes."""
    pos = header_size
    for _ in range(vlrs):
        f.seek(pos)
        raw = f.read(_VLR_HEADER_BYTES)
        if len(raw) < _VLR_HEADER_BYTES:
            return  # laspy reports the damage
        user_id = raw[2:18].rstrip(b"\0")
        record_id, length = struct.unpack_from("<HH", raw, 18)
        if user_id == b"laszip encoded" and record_id == 22204 and length >= 16:
            (chunk_size,) = struct.unpack("<I", f.read(16)[12:16])
            if chunk_size != 0xFFFFFFFF and chunk_size > max(count, _LAZ_CHUNK_LIMIT):
                raise PointCloudFormatError(
                    f"{kind} laszip record: chunk size {chunk_size} points is absurd for a file "
                    f"of {count} points"
                )
            return
        pos += _VLR_HEADER_BYTES + length
        if pos > end:
            return


def read_las(path: str | os.PathLike[str], max_points: int, compressed: bool) -> LoadedCloud:
    """Read a LAS (``compressed`` False) or LAZ file into a PointCloud."""
    import laspy  # engines stay inside the function that uses them

    kind = "LAZ" if compressed else "LAS"
    file_size = os.path.getsize(path)
    _check_header(path, kind, file_size, max_points)
    try:
        with laspy.open(os.fspath(path)) as reader:
            header = reader.header
            count = int(header.point_count)
            check_point_count(count, max_points, f"{kind} header")
            record = int(header.point_format.size)
            if not header.are_points_compressed and count * record > file_size:
                raise PointCloudFormatError(
                    f"{kind} data truncated: {count} points of {record} bytes cannot fit in "
                    f"{file_size} bytes"
                )
            las = reader.read()
    except (PointCloudFormatError, KeyboardInterrupt, SystemExit):
        raise
    except BaseException as err:
        # laspy and lazrs raise many kinds, and a Rust panic in lazrs arrives as a
        # BaseException (pyo3's PanicException): each means a malformed file.
        raise PointCloudFormatError(f"{kind} file is malformed: {err}") from None
    if len(las.points) != count:
        raise PointCloudFormatError(
            f"{kind} data truncated: {len(las.points)} of {count} points present"
        )
    scales = np.asarray(las.header.scales, dtype=np.float64)
    offsets = np.asarray(las.header.offsets, dtype=np.float64)
    if not (np.isfinite(scales).all() and (scales > 0).all() and np.isfinite(offsets).all()):
        raise PointCloudFormatError(f"{kind} header: bad scales {scales} or offsets {offsets}")
    raw = [np.asarray(las.X), np.asarray(las.Y), np.asarray(las.Z)]
    # The offsets are taken out first, so with origin == offsets the local values are exact.
    columns = [r.astype(np.float64) * s for r, s in zip(raw, scales, strict=True)]
    frame = localise(columns, base=offsets, recorded_origin=offsets)
    fields: dict[str, NDArray[Any]] = {"intensity": np.asarray(las.intensity, dtype=np.uint16)}
    names = ["x", "y", "z", "intensity"]
    dims = set(las.point_format.dimension_names)
    if {"red", "green", "blue"} <= dims:
        rgb16 = np.stack([np.asarray(las.red), np.asarray(las.green), np.asarray(las.blue)], 1)
        # LAS colour is 16-bit; some writers store 8-bit values in it unscaled.
        fields["rgb"] = (rgb16 if rgb16.max(initial=0) <= 255 else rgb16 >> 8).astype(np.uint8)
        names.append("rgb")
    for name in las.point_format.extra_dimension_names:
        if name in fields or name in ("x", "y", "z"):
            raise PointCloudFormatError(f"{kind}: extra dimension {name!r} clashes with a field")
        fields[name] = np.array(las[name])
        names.append(name)
    cloud = PointCloud(frame.points, fields, frame.origin, width=count, height=1)
    return LoadedCloud(cloud, names, "laz" if compressed else "las")


def _integer_intensity(values: NDArray[Any]) -> NDArray[np.uint16]:
    arr = np.asarray(values)
    if arr.ndim != 1:
        raise PointCloudFormatError(f"LAS write: field 'intensity' must be (N,), got {arr.shape}")
    if len(arr):
        bad = ~np.isfinite(arr) | (arr != np.round(arr)) | (arr < 0) | (arr > 65535)
        if bad.any():
            example = arr[np.flatnonzero(bad)[0]]
            raise PointCloudFormatError(
                "LAS write: field 'intensity' must be integers 0..65535 (LAS stores uint16), "
                f"got values such as {example!r}; scale it, or write PCD, PLY or NPZ"
            )
    return arr.astype(np.uint16)


def write_las(path: str | os.PathLike[str], cloud: PointCloud, compressed: bool) -> None:
    """Write ``cloud`` as LAS (``compressed`` False) or LAZ with a 0.0001 m scale."""
    import laspy

    where = "LAZ write" if compressed else "LAS write"
    check_field_names(cloud, where)
    check_numeric_fields(cloud, where)
    check_rgb_field(cloud, where)
    n = len(cloud)
    if not cloud.finite_mask.all():
        raise PointCloudFormatError(
            f"{where}: LAS cannot store non-finite coordinates ({n - int(cloud.finite_mask.sum())} "
            "points); write cloud.finite() instead"
        )
    ints = np.round(cloud.points.astype(np.float64) / SCALE_M)
    if n and (ints.min() < _INT32.min or ints.max() > _INT32.max):
        raise PointCloudFormatError(
            f"{where}: points reach {np.abs(cloud.points).max():.1f} m from the origin, beyond "
            "what 32-bit integers hold at 0.1 mm"
        )
    has_rgb = "rgb" in cloud.fields
    header = laspy.LasHeader(point_format=2 if has_rgb else 0, version="1.2")
    header.scales = np.full(3, SCALE_M)
    header.offsets = cloud.origin
    extras: dict[str, NDArray[Any]] = {}
    for name, values in cloud.fields.items():
        if name in ("intensity", "rgb"):
            continue
        arr = np.asarray(values)
        if arr.dtype.kind == "b":
            arr = arr.astype(np.uint8)
        elif arr.dtype == np.float16:
            arr = arr.astype(np.float32)
        if arr.ndim == 2 and arr.shape[1] > 3:
            raise PointCloudFormatError(
                f"{where}: field {name!r} has {arr.shape[1]} columns; LAS extra bytes hold 1 to 3"
            )
        if name in {d.lower() for d in header.point_format.dimension_names} | {"x", "y", "z"}:
            raise PointCloudFormatError(
                f"{where}: field {name!r} clashes with a standard LAS dimension"
            )
        type_ = arr.dtype.str[1:] if arr.ndim == 1 else f"{arr.shape[1]}{arr.dtype.str[1:]}"
        header.add_extra_dim(laspy.ExtraBytesParams(name=name, type=type_))
        extras[name] = arr
    las = laspy.LasData(header)
    las.X = ints[:, 0].astype(np.int32)
    las.Y = ints[:, 1].astype(np.int32)
    las.Z = ints[:, 2].astype(np.int32)
    if "intensity" in cloud.fields:
        las.intensity = _integer_intensity(cloud.fields["intensity"])
    if has_rgb:
        # 8-bit colour spread over LAS's 16 bits (x257), so readers see the full range.
        rgb = np.asarray(cloud.fields["rgb"]).astype(np.uint16) * 257
        las.red, las.green, las.blue = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    for name, arr in extras.items():
        las[name] = arr

    def write(f: BinaryIO) -> None:
        las.write(f, do_compress=compressed)

    atomic_write(Path(path), write)
