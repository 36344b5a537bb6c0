"""PCD files, per PCL's "The PCD file format" (v0.7, and the older .5/.6 headers).

Reads DATA ascii, binary and binary_compressed with any field order, padding fields ``_``,
TYPE I/U/F of SIZE 1/2/4/8 (F only 4/8), COUNT > 1, packed ``rgb`` / ``rgba`` and organised
clouds. Validation comes before allocation: a header must end within HEADER_LIMIT_BYTES, the
claimed sizes must match the file, and anything inconsistent raises PointCloudFormatError.

Byte order is little-endian, as PCL writes on every platform it runs on.
"""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO, Literal

import numpy as np
from numpy.typing import NDArray

from tubewatch.io import lzf
from tubewatch.io._common import (
    HEADER_LIMIT_BYTES,
    LoadedCloud,
    PointCloudFormatError,
    atomic_write,
    check_field_names,
    check_numeric_fields,
    check_point_count,
    check_rgb_field,
    format_origin_comment,
    localise,
    pack_rgb,
    parse_ascii_numbers,
    parse_origin_comment,
    read_exact,
    read_head,
    unpack_rgb,
)
from tubewatch.scan.types import PointCloud

PcdData = Literal["ascii", "binary", "binary_compressed"]
DATA_KINDS: tuple[str, ...] = ("ascii", "binary", "binary_compressed")
KEYWORDS = ("VERSION", "FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT", "POINTS")
REQUIRED = ("FIELDS", "SIZE", "TYPE", "WIDTH", "HEIGHT", "POINTS")
VERSIONS = (".5", "0.5", ".6", "0.6", ".7", "0.7")
SIZES_BY_TYPE = {"I": (1, 2, 4, 8), "U": (1, 2, 4, 8), "F": (4, 8)}
MAX_COUNT = 1_000_000
MAX_POINT_SIZE = 1 << 20
_TRAILING_CHUNK = 1 << 20


@dataclass(frozen=True)
class PcdField:
    """One entry of FIELDS with its SIZE, TYPE and COUNT."""

    name: str
    size: int
    type: str
    count: int

    @property
    def dtype(self) -> np.dtype[Any]:
        """The little-endian numpy dtype of one value."""
        kind = {"I": "i", "U": "u", "F": "f"}[self.type]
        return np.dtype(f"<{kind}{self.size}")

    @property
    def nbytes(self) -> int:
        return self.size * self.count

    @property
    def is_packed_colour(self) -> bool:
        return (
            self.name in ("rgb", "rgba") and self.count == 1 and self.size == 4 and self.type != "I"
        )


@dataclass(frozen=True)
class PcdHeader:
    """A validated PCD header; ``data_offset`` is where the DATA section starts in the file."""

    fields: list[PcdField]
    width: int
    height: int
    points: int
    data: str
    data_offset: int
    version: str | None = None
    origin: NDArray[np.float64] | None = None
    viewpoint: NDArray[np.float64] | None = None
    """(7,) tx ty tz qw qx qy qz as written (absolute translation); None without the line."""

    @property
    def point_size(self) -> int:
        return sum(f.nbytes for f in self.fields)


def _uint(value: str, what: str) -> int:
    if not value.isdigit():
        raise PointCloudFormatError(f"PCD header: {what} {value!r} is not a non-negative integer")
    return int(value)


def _entries(name: str, values: list[str], fields: int) -> list[str]:
    if len(values) != fields:
        raise PointCloudFormatError(
            f"PCD header: {name} has {len(values)} entries for {fields} FIELDS"
        )
    return values


def parse_header(head: bytes, max_points: int) -> PcdHeader:
    """Parse and validate the header at the start of ``head`` (the file's first bytes)."""
    seen: dict[str, list[str]] = {}
    origin: NDArray[np.float64] | None = None
    pos = 0
    line_no = 0
    data_offset = -1
    while True:
        nl = head.find(b"\n", pos)
        if nl < 0:
            if len(head) >= HEADER_LIMIT_BYTES:
                raise PointCloudFormatError(
                    f"PCD header: no DATA line within the first {HEADER_LIMIT_BYTES} bytes"
                )
            raise PointCloudFormatError("PCD header: missing DATA line (file ends in the header)")
        raw = head[pos:nl]
        pos = nl + 1
        line_no += 1
        try:
            text = raw.decode("ascii").strip()
        except UnicodeDecodeError:
            raise PointCloudFormatError(
                f"PCD header line {line_no}: not ASCII text (is this a PCD file?)"
            ) from None
        if not text:
            continue
        if text.startswith("#"):
            origin = parse_origin_comment(text[1:]) if origin is None else origin
            continue
        key, *values = text.split()
        if key == "DATA":
            if len(values) != 1 or values[0] not in DATA_KINDS:
                raise PointCloudFormatError(
                    f"PCD header: DATA {' '.join(values)!r} is not one of {', '.join(DATA_KINDS)}"
                )
            seen[key] = values
            data_offset = pos
            break
        if key not in KEYWORDS:
            raise PointCloudFormatError(f"PCD header line {line_no}: unknown keyword {key!r}")
        if key in seen:
            raise PointCloudFormatError(f"PCD header line {line_no}: {key} given twice")
        seen[key] = values

    missing = [k for k in REQUIRED if k not in seen]
    if missing:
        raise PointCloudFormatError(f"PCD header: missing {', '.join(missing)}")
    version = None
    if "VERSION" in seen:
        if len(seen["VERSION"]) != 1 or seen["VERSION"][0] not in VERSIONS:
            raise PointCloudFormatError(
                f"PCD header: unsupported VERSION {' '.join(seen['VERSION'])!r}"
            )
        version = seen["VERSION"][0]

    names = seen["FIELDS"]
    if not names:
        raise PointCloudFormatError("PCD header: FIELDS is empty")
    nf = len(names)
    sizes = [_uint(v, "SIZE entry") for v in _entries("SIZE", seen["SIZE"], nf)]
    types = _entries("TYPE", seen["TYPE"], nf)
    counts_raw = _entries("COUNT", seen["COUNT"], nf) if "COUNT" in seen else ["1"] * nf
    counts = [_uint(v, "COUNT entry") for v in counts_raw]
    fields: list[PcdField] = []
    for name, size, type_, count in zip(names, sizes, types, counts, strict=True):
        if type_ not in SIZES_BY_TYPE:
            raise PointCloudFormatError(
                f"PCD header: TYPE {type_!r} of field {name!r} is not one of I, U, F"
            )
        if size not in SIZES_BY_TYPE[type_]:
            raise PointCloudFormatError(
                f"PCD header: unsupported TYPE {type_} with SIZE {size} for field {name!r}"
            )
        if not 1 <= count <= MAX_COUNT:
            raise PointCloudFormatError(
                f"PCD header: COUNT {count} of field {name!r} is outside 1..{MAX_COUNT}"
            )
        if name != "_" and any(f.name == name for f in fields):
            raise PointCloudFormatError(f"PCD header: field {name!r} appears twice in FIELDS")
        fields.append(PcdField(name, size, type_, count))
    for axis in ("x", "y", "z"):
        match = [f for f in fields if f.name == axis]
        if not match:
            raise PointCloudFormatError(f"PCD header: FIELDS has no {axis!r}")
        if match[0].count != 1:
            raise PointCloudFormatError(f"PCD header: field {axis!r} has COUNT {match[0].count}")

    def single(key: str) -> int:
        values = seen[key]
        if len(values) != 1:
            raise PointCloudFormatError(f"PCD header: {key} needs one value, got {len(values)}")
        return _uint(values[0], key)

    width, height, points = single("WIDTH"), single("HEIGHT"), single("POINTS")
    check_point_count(points, max_points, "PCD header: POINTS")
    if width * height != points:
        raise PointCloudFormatError(
            f"PCD header: WIDTH {width} x HEIGHT {height} = {width * height} != POINTS {points}"
        )
    viewpoint = None
    if "VIEWPOINT" in seen:
        vp = seen["VIEWPOINT"]
        try:
            ok = len(vp) == 7 and all(np.isfinite(float(v)) for v in vp)
        except ValueError:
            ok = False
        if not ok:
            raise PointCloudFormatError(
                f"PCD header: VIEWPOINT must be 7 finite numbers, got {' '.join(vp)!r}"
            )
        viewpoint = np.array([float(v) for v in vp])
    header = PcdHeader(
        fields, width, height, points, seen["DATA"][0], data_offset, version, origin, viewpoint
    )
    if header.point_size > MAX_POINT_SIZE:
        raise PointCloudFormatError(
            f"PCD header: {header.point_size} bytes per point exceed {MAX_POINT_SIZE}"
        )
    return header


# ---------------------------------------------------------------------------------------------
# Reading


def read_pcd(path: str | os.PathLike[str], max_points: int) -> LoadedCloud:
    """Read a PCD file into a PointCloud (see the module docstring for what is supported)."""
    with open(path, "rb") as f:
        head, file_size = read_head(f, "PCD")
        header = parse_header(head, max_points)
        f.seek(header.data_offset)
        left = file_size - header.data_offset
        if header.data == "binary":
            columns = _read_binary(f, header, left)
        elif header.data == "binary_compressed":
            columns = _read_compressed(f, header, left)
        else:
            columns = _read_ascii(f, header, left)
    return _assemble(header, columns)


def _read_binary(f: BinaryIO, header: PcdHeader, left: int) -> list[NDArray[Any]]:
    need = header.points * header.point_size
    if left < need:
        raise PointCloudFormatError(
            f"PCD binary data truncated: {left} bytes for {header.points} points of "
            f"{header.point_size} bytes ({need} expected)"
        )
    if left > need:
        raise PointCloudFormatError(
            f"PCD binary data: {left - need} trailing bytes after {header.points} points "
            "(POINTS too small, or garbage appended)"
        )
    buf = read_exact(f, need, "PCD binary data")
    names, formats, offsets = [], [], []
    offset = 0
    for i, fld in enumerate(header.fields):
        if fld.name != "_":
            names.append(f"f{i}")
            formats.append(fld.dtype if fld.count == 1 else np.dtype((fld.dtype, (fld.count,))))
            offsets.append(offset)
        offset += fld.nbytes
    record = np.dtype(
        {"names": names, "formats": formats, "offsets": offsets, "itemsize": header.point_size}
    )
    table = np.frombuffer(buf, dtype=record, count=header.points)
    columns: list[NDArray[Any]] = []
    for i, fld in enumerate(header.fields):
        if fld.name != "_":
            columns.append(table[f"f{i}"].astype(fld.dtype.newbyteorder("=")))
    return columns


def _read_compressed(f: BinaryIO, header: PcdHeader, left: int) -> list[NDArray[Any]]:
    if left < 8:
        raise PointCloudFormatError(
            f"PCD binary_compressed data truncated: {left} bytes where the 8-byte size header "
            "should be"
        )
    compressed, uncompressed = struct.unpack("<II", read_exact(f, 8, "PCD binary_compressed"))
    need = header.points * header.point_size
    if uncompressed != need:
        raise PointCloudFormatError(
            f"PCD binary_compressed: uncompressed size {uncompressed} does not match "
            f"{header.points} points x {header.point_size} bytes = {need}"
        )
    if compressed > left - 8:
        raise PointCloudFormatError(
            f"PCD binary_compressed: compressed size {compressed} exceeds the {left - 8} bytes "
            "left in the file (truncated?)"
        )
    if need and not compressed:
        raise PointCloudFormatError("PCD binary_compressed: compressed size 0 for non-empty data")
    block = read_exact(f, compressed, "PCD binary_compressed data")
    # PCL pads its files with zero bytes after the block; anything else is garbage.
    while chunk := f.read(_TRAILING_CHUNK):
        if chunk.count(0) != len(chunk):
            raise PointCloudFormatError(
                "PCD binary_compressed: non-zero trailing bytes after the compressed block"
            )
    raw = lzf.decompress(block, uncompressed)
    # Decompressed data is field by field: all x, then all y, ...
    columns: list[NDArray[Any]] = []
    offset = 0
    n = header.points
    for fld in header.fields:
        nbytes = n * fld.nbytes
        if fld.name != "_":
            values = np.frombuffer(raw, dtype=fld.dtype, count=n * fld.count, offset=offset)
            values = values.astype(fld.dtype.newbyteorder("="))
            columns.append(values if fld.count == 1 else values.reshape(n, fld.count))
        offset += nbytes
    return columns


def _read_ascii(f: BinaryIO, header: PcdHeader, left: int) -> list[NDArray[Any]]:
    n = header.points
    per_row = sum(fld.count for fld in header.fields)
    if n and left < n * per_row * 2 - 1:
        # Every value takes a character and a separator: the file is too short to hold them.
        raise PointCloudFormatError(
            f"PCD ascii data truncated: {left} bytes cannot hold {n} points of {per_row} values"
        )
    rows = [r for r in (line.split() for line in f.read().splitlines()) if r]
    if len(rows) < n:
        raise PointCloudFormatError(f"PCD ascii data truncated: {len(rows)} rows for {n} points")
    if len(rows) > n:
        raise PointCloudFormatError(
            f"PCD ascii data: {len(rows) - n} trailing rows after {n} points"
        )
    for i, row in enumerate(rows):
        if len(row) != per_row:
            raise PointCloudFormatError(
                f"PCD ascii data row {i + 1}: {len(row)} values, expected {per_row}"
            )
    table = np.array(rows, dtype=np.bytes_).reshape(n, per_row)
    columns: list[NDArray[Any]] = []
    col = 0
    for fld in header.fields:
        text = table[:, col : col + fld.count]
        col += fld.count
        if fld.name == "_":
            continue
        values = _parse_ascii(text, fld)
        columns.append(values[:, 0] if fld.count == 1 else values)
    return columns


def _parse_ascii(text: NDArray[np.bytes_], fld: PcdField) -> NDArray[Any]:
    """(N, COUNT) tokens of one field to values of the field's type."""
    name, type_name = f"field {fld.name!r}", f"{fld.type}{fld.size}"
    if not (fld.is_packed_colour and fld.type == "F"):
        return parse_ascii_numbers(text, fld.dtype, "PCD ascii data", name, type_name)
    # PCL writes packed float colours in ascii as the unsigned integer of their bits.
    digits = np.char.isdigit(text)
    bits = np.zeros(text.shape, dtype=np.uint32)
    if digits.any():
        as_int = parse_ascii_numbers(
            text[digits], np.dtype(np.uint64), "PCD ascii data", name, "U8"
        )
        if (as_int > 0xFFFFFFFF).any():
            raise PointCloudFormatError(f"PCD ascii data: field {fld.name!r} out of range")
        bits[digits] = as_int
    if (~digits).any():
        as_float = parse_ascii_numbers(
            text[~digits], np.dtype(np.float32), "PCD ascii data", name, type_name
        )
        bits[~digits] = as_float.view(np.uint32)
    return bits.view(np.float32)


def _assemble(header: PcdHeader, columns: list[NDArray[Any]]) -> LoadedCloud:
    named = [f for f in header.fields if f.name != "_"]
    by_name = {f.name: c for f, c in zip(named, columns, strict=True)}
    frame = localise([by_name["x"], by_name["y"], by_name["z"]], recorded_origin=header.origin)
    fields: dict[str, NDArray[Any]] = {}

    def put(name: str, values: NDArray[Any]) -> None:
        if name in fields:
            raise PointCloudFormatError(f"PCD: two fields of the file both give field {name!r}")
        fields[name] = values

    for fld in named:
        if fld.name in ("x", "y", "z"):
            continue
        values = by_name[fld.name]
        if fld.is_packed_colour:
            put("rgb", unpack_rgb(values))
            if fld.name == "rgba":
                put("alpha", (values.view(np.uint32) >> 24).astype(np.uint8))
        else:
            put(fld.name, values)
    viewpoint = None
    if header.viewpoint is not None:
        # The file's frame is absolute; the cloud's is local to its origin.
        viewpoint = header.viewpoint.copy()
        viewpoint[:3] -= frame.origin
    cloud = PointCloud(
        frame.points,
        fields,
        frame.origin,
        width=header.width,
        height=header.height,
        viewpoint=viewpoint,
    )
    return LoadedCloud(cloud, [f.name for f in named], "pcd")


# ---------------------------------------------------------------------------------------------
# Writing


@dataclass(frozen=True)
class _OutColumn:
    field: PcdField
    values: NDArray[Any]  # (N,) or (N, COUNT), already of field.dtype


_PCD_TYPE = {"i": "I", "u": "U", "f": "F"}


def _columns_for(cloud: PointCloud, data: str) -> list[_OutColumn]:
    where = "PCD write"
    check_field_names(cloud, where)
    check_numeric_fields(cloud, where)
    check_rgb_field(cloud, where)
    out: list[_OutColumn] = []
    if np.any(cloud.origin != 0.0):
        # Absolute float64 coordinates: the only standard way to keep millimetres far out.
        absolute = cloud.absolute()
        for i, axis in enumerate("xyz"):
            out.append(_OutColumn(PcdField(axis, 8, "F", 1), absolute[:, i]))
    else:
        for i, axis in enumerate("xyz"):
            out.append(_OutColumn(PcdField(axis, 4, "F", 1), cloud.points[:, i]))
    rgb = cloud.fields.get("rgb")
    for name, values in cloud.fields.items():
        arr = np.asarray(values)
        if name == "rgb":
            alpha = cloud.fields.get("alpha")
            if alpha is not None:
                out.append(_OutColumn(PcdField("rgba", 4, "U", 1), pack_rgb(arr, alpha)))
            elif data == "ascii":
                # In text, PCL writes the colour bits as an integer even in an F field, and
                # Open3D then parses that integer as a float; TYPE U is read alike by both.
                out.append(_OutColumn(PcdField("rgb", 4, "U", 1), pack_rgb(arr)))
            else:
                # PCL's PointXYZRGB: the packed colour bits stored in a float32 field.
                out.append(_OutColumn(PcdField("rgb", 4, "F", 1), pack_rgb(arr).view(np.float32)))
            continue
        if name == "alpha" and rgb is not None:
            continue  # packed into rgba above
        if arr.dtype.kind == "b":
            arr = arr.astype(np.uint8)
        elif arr.dtype == np.float16:
            arr = arr.astype(np.float32)  # PCD has no 2-byte float; float32 holds it exactly
        count = 1 if arr.ndim == 1 else arr.shape[1]
        fld = PcdField(name, arr.dtype.itemsize, _PCD_TYPE[arr.dtype.kind], count)
        out.append(_OutColumn(fld, arr))
    return out


def _header_text(cloud: PointCloud, columns: list[_OutColumn], data: str) -> bytes:
    n = len(cloud)
    width, height = (cloud.width, cloud.height) if cloud.width * cloud.height == n else (n, 1)
    lines = ["# .PCD v0.7 - Point Cloud Data file format"]
    if np.any(cloud.origin != 0.0):
        lines.append("# " + format_origin_comment(cloud.origin))
    lines += [
        "VERSION 0.7",
        "FIELDS " + " ".join(c.field.name for c in columns),
        "SIZE " + " ".join(str(c.field.size) for c in columns),
        "TYPE " + " ".join(c.field.type for c in columns),
        "COUNT " + " ".join(str(c.field.count) for c in columns),
        f"WIDTH {width}",
        f"HEIGHT {height}",
        "VIEWPOINT " + _viewpoint_text(cloud),
        f"POINTS {n}",
        f"DATA {data}",
    ]
    return ("\n".join(lines) + "\n").encode("ascii")


def _viewpoint_text(cloud: PointCloud) -> str:
    if cloud.viewpoint is None:
        return "0 0 0 1 0 0 0"
    vp = cloud.viewpoint.copy()
    vp[:3] += cloud.origin
    return " ".join(f"{v:.17g}" for v in vp)


def _ascii_body(columns: list[_OutColumn], n: int) -> bytes:
    texts: list[list[str]] = []
    for col in columns:
        values = col.values.reshape(n, col.field.count)
        kind = values.dtype.kind
        # 9 significant digits round-trip float32 exactly, 17 float64.
        fmt = "%.9g" if values.dtype == np.float32 else "%.17g" if kind == "f" else "%d"
        for j in range(values.shape[1]):
            texts.append([fmt % v for v in values[:, j].tolist()])
    lines = [" ".join(parts) for parts in zip(*texts, strict=True)]
    return ("\n".join(lines) + ("\n" if lines else "")).encode("ascii")


def write_pcd(path: str | os.PathLike[str], cloud: PointCloud, data: str = "binary") -> None:
    """Write ``cloud`` as PCD v0.7 with DATA ``ascii``, ``binary`` or ``binary_compressed``.

    Coordinates are float32 when the origin is zero, else absolute float64 (with the origin in
    a header comment so TubeWatch reads the same split back). ``rgb`` (N, 3) uint8 is packed
    into a float32 as PCL does (in ascii into a uint32, which PCL and Open3D both read as
    written; with ``alpha``, into a uint32 ``rgba``); other fields keep
    their dtype (bool as U1, float16 as F4); (N, K) fields get COUNT K.
    """
    if data not in DATA_KINDS:
        raise ValueError(f"pcd_data must be one of {', '.join(DATA_KINDS)}, got {data!r}")
    columns = _columns_for(cloud, data)
    n = len(cloud)
    header = _header_text(cloud, columns, data)
    if data == "ascii":
        body = _ascii_body(columns, n)
    elif data == "binary":
        record = np.dtype(
            [(f"f{i}", c.field.dtype, (c.field.count,)) for i, c in enumerate(columns)]
        )
        table = np.empty(n, dtype=record)
        for i, c in enumerate(columns):
            table[f"f{i}"] = c.values.reshape(n, c.field.count)
        body = table.tobytes()
    else:
        raw = b"".join(
            np.ascontiguousarray(c.values, dtype=c.field.dtype).tobytes() for c in columns
        )
        block = lzf.compress(raw) if raw else b""
        body = struct.pack("<II", len(block), len(raw)) + block

    def write(f: BinaryIO) -> None:
        f.write(header)
        f.write(body)

    atomic_write(Path(path), write)
