"""NPZ files: TubeWatch's own lossless format (numpy's zip of .npy arrays).

Arrays: ``points`` (N, 3) float32 (float64 accepted), ``origin`` (3,) float64, ``width`` and
``height`` (scalars), and one ``field_<name>`` (N,) or (N, K) per field. Loading never
unpickles (allow_pickle=False); every array's header is checked against the limits before
its data is read, and any other array in the file is an error.
"""

from __future__ import annotations

import os
import zipfile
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
    localise,
)
from tubewatch.scan.types import PointCloud

FIELD_PREFIX = "field_"
_SCALARS = ("width", "height")


def _member_shape(
    archive: zipfile.ZipFile, info: zipfile.ZipInfo
) -> tuple[tuple[int, ...], np.dtype[Any]]:
    """Shape and dtype from a member's .npy header, read without reading its data."""
    with archive.open(info) as member:
        version = np.lib.format.read_magic(member)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(member)
        elif version == (2, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(member)
        else:
            raise PointCloudFormatError(f"NPZ array {info.filename!r}: .npy version {version}")
        header_size = member.tell()
    if dtype.hasobject:
        raise PointCloudFormatError(f"NPZ array {info.filename!r} holds Python objects")
    expected = header_size + int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    if info.file_size != expected:
        raise PointCloudFormatError(
            f"NPZ array {info.filename!r}: {info.file_size} bytes, its header implies {expected}"
        )
    return tuple(shape), dtype


def read_npz(path: str | os.PathLike[str], max_points: int) -> LoadedCloud:
    """Read a TubeWatch NPZ file into a PointCloud."""
    try:
        with zipfile.ZipFile(path) as archive:
            infos = {i.filename.removesuffix(".npy"): i for i in archive.infolist()}
            if "points" not in infos:
                raise PointCloudFormatError("NPZ file has no 'points' array")
            unknown = [k for k in infos if k not in ("points", "origin", *_SCALARS)
                       and not k.startswith(FIELD_PREFIX)]  # fmt: skip
            if unknown:
                raise PointCloudFormatError(f"NPZ file has unknown array {unknown[0]!r}")
            shapes = {k: _member_shape(archive, i) for k, i in infos.items()}
            shape, dtype = shapes["points"]
            if len(shape) != 2 or shape[1] != 3 or dtype.kind != "f":
                raise PointCloudFormatError(
                    f"NPZ 'points' must be (N, 3) floats, got {dtype} {shape}"
                )
            n = shape[0]
            check_point_count(n, max_points, "NPZ 'points'")
            for key, (shp, dt) in shapes.items():
                if key.startswith(FIELD_PREFIX):
                    if len(shp) not in (1, 2) or shp[0] != n or dt.kind not in "biuf":
                        raise PointCloudFormatError(
                            f"NPZ {key!r} must be (N,) or (N, K) numbers for N = {n}, "
                            f"got {dt} {shp}"
                        )
                elif key == "origin" and (shp != (3,) or dt.kind not in "iuf"):
                    raise PointCloudFormatError(
                        f"NPZ 'origin' must be (3,) numbers, got {dt} {shp}"
                    )
                elif key in _SCALARS and (shp != () or dt.kind not in "iu"):
                    raise PointCloudFormatError(
                        f"NPZ {key!r} must be an integer scalar, got {dt} {shp}"
                    )
            with np.load(path, allow_pickle=False) as data:
                arrays = {k: np.asarray(data[k]) for k in infos}
    except PointCloudFormatError:
        raise
    except (zipfile.BadZipFile, ValueError, OSError, EOFError, KeyError) as err:
        raise PointCloudFormatError(f"NPZ file is malformed: {err}") from None
    except Exception as err:  # zlib and zipfile raise a zoo of errors on damaged archives
        raise PointCloudFormatError(f"NPZ file is malformed: {type(err).__name__}: {err}") from None
    return _assemble(arrays, n)


def _assemble(arrays: dict[str, NDArray[Any]], n: int) -> LoadedCloud:
    points = arrays["points"]
    origin = arrays.get("origin", np.zeros(3)).astype(np.float64)
    if not np.isfinite(origin).all():
        raise PointCloudFormatError(f"NPZ 'origin' is not finite: {origin}")
    if points.dtype == np.float32:
        local = points
    else:
        # float64 points keep their precision only once re-centred.
        frame = localise([points[:, 0], points[:, 1], points[:, 2]], base=origin,
                         recorded_origin=origin)  # fmt: skip
        local, origin = frame.points, frame.origin
    height = int(arrays.get("height", 1))
    width = int(arrays.get("width", n // max(height, 1)))
    if width * height != n or height < 1:
        raise PointCloudFormatError(f"NPZ width {width} x height {height} != {n} points")
    fields = {k[len(FIELD_PREFIX) :]: v for k, v in arrays.items() if k.startswith(FIELD_PREFIX)}
    if any(not name for name in fields):
        raise PointCloudFormatError("NPZ has a field with an empty name")
    cloud = PointCloud(local, fields, origin, width=width, height=height)
    return LoadedCloud(cloud, ["x", "y", "z", *fields], "npz")


def write_npz(path: str | os.PathLike[str], cloud: PointCloud) -> None:
    """Write ``cloud`` losslessly: points, origin, width, height and every field."""
    check_field_names(cloud, "NPZ write")
    check_numeric_fields(cloud, "NPZ write")
    arrays: dict[str, NDArray[Any]] = {
        "points": np.ascontiguousarray(cloud.points, dtype=np.float32),
        "origin": np.asarray(cloud.origin, dtype=np.float64),
        "width": np.asarray(cloud.width, dtype=np.int64),
        "height": np.asarray(cloud.height, dtype=np.int64),
    }
    for name, values in cloud.fields.items():
        arrays[FIELD_PREFIX + name] = np.ascontiguousarray(values)

    def write(f: BinaryIO) -> None:
        np.savez(f, **arrays)  # type: ignore[arg-type]  # numpy's stub: **arrays may bind allow_pickle

    atomic_write(Path(path), write)
