"""PLY files: ascii, binary_little_endian and binary_big_endian.

The ``vertex`` element gives the points: x, y, z and any scalar properties, kept as fields
under their own names, except that uchar ``red green blue`` become one (N, 3) uint8 field
``rgb`` (``alpha`` stays beside it) and CloudCompare's ``scalar_`` prefix is dropped
(``scalar_intensity`` -> ``intensity``). Other elements (faces with list properties, ...) are
walked over and checked for size but not kept. Writing is binary little-endian.
"""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
from numpy.typing import NDArray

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
    parse_ascii_numbers,
    parse_origin_comment,
    read_exact,
    read_head,
)
from tubewatch.scan.types import PointCloud

TYPES: dict[str, str] = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip
FORMATS = {"ascii": "", "binary_little_endian": "<", "binary_big_endian": ">"}
_WRITE_TYPE = {"i1": "char", "u1": "uchar", "i2": "short", "u2": "ushort",
               "i4": "int", "u4": "uint", "f4": "float", "f8": "double"}  # fmt: skip


@dataclass(frozen=True)
class PlyProperty:
    """A property: scalar (``count_type`` None) or list (count type, then item type)."""

    name: str
    type: str  # numpy kind+size, e.g. "f4"; for a list, the item type
    count_type: str | None = None


@dataclass(frozen=True)
class PlyElement:
    name: str
    count: int
    properties: list[PlyProperty]

    @property
    def has_lists(self) -> bool:
        return any(p.count_type is not None for p in self.properties)


@dataclass(frozen=True)
class PlyHeader:
    format: str
    elements: list[PlyElement]
    data_offset: int
    origin: NDArray[np.float64] | None


def _type(name: str, line_no: int) -> str:
    if name not in TYPES:
        raise PointCloudFormatError(f"PLY header line {line_no}: unknown property type {name!r}")
    return TYPES[name]


def parse_header(head: bytes, max_points: int) -> PlyHeader:
    """Parse and validate the header at the start of ``head`` (the file's first bytes)."""
    if not head.startswith((b"ply\n", b"ply\r\n")):
        raise PointCloudFormatError("PLY header: file does not start with 'ply'")
    pos = head.index(b"\n") + 1
    line_no = 1
    fmt: str | None = None
    origin: NDArray[np.float64] | None = None
    elements: list[PlyElement] = []
    while True:
        nl = head.find(b"\n", pos)
        if nl < 0:
            if len(head) >= HEADER_LIMIT_BYTES:
                raise PointCloudFormatError(
                    f"PLY header: no end_header within the first {HEADER_LIMIT_BYTES} bytes"
                )
            raise PointCloudFormatError("PLY header: missing end_header (file ends in the header)")
        line_no += 1
        try:
            text = head[pos:nl].decode("ascii").strip()
        except UnicodeDecodeError:
            raise PointCloudFormatError(f"PLY header line {line_no}: not ASCII text") from None
        pos = nl + 1
        words = text.split()
        if not words:
            continue
        key = words[0]
        if key == "end_header":
            break
        if key in ("comment", "obj_info"):
            if key == "comment":
                origin = parse_origin_comment(text[len("comment") :]) if origin is None else origin
            continue
        if key == "format":
            if fmt is not None:
                raise PointCloudFormatError(f"PLY header line {line_no}: format given twice")
            if len(words) != 3 or words[1] not in FORMATS or words[2] != "1.0":
                raise PointCloudFormatError(
                    f"PLY header line {line_no}: unsupported format {' '.join(words[1:])!r}"
                )
            fmt = words[1]
        elif key == "element":
            if len(words) != 3 or not words[2].isdigit():
                raise PointCloudFormatError(f"PLY header line {line_no}: bad element line {text!r}")
            if any(e.name == words[1] for e in elements):
                raise PointCloudFormatError(
                    f"PLY header line {line_no}: element {words[1]!r} given twice"
                )
            elements.append(PlyElement(words[1], int(words[2]), []))
        elif key == "property":
            if not elements:
                raise PointCloudFormatError(
                    f"PLY header line {line_no}: property before any element"
                )
            if len(words) == 5 and words[1] == "list":
                count_type = _type(words[2], line_no)
                if count_type[0] == "f":
                    raise PointCloudFormatError(
                        f"PLY header line {line_no}: list count type {words[2]!r} is not an integer"
                    )
                prop = PlyProperty(words[4], _type(words[3], line_no), count_type)
            elif len(words) == 3 and words[1] != "list":
                prop = PlyProperty(words[2], _type(words[1], line_no))
            else:
                raise PointCloudFormatError(
                    f"PLY header line {line_no}: bad property line {text!r}"
                )
            props = elements[-1].properties
            if any(p.name == prop.name for p in props):
                raise PointCloudFormatError(
                    f"PLY header line {line_no}: property {prop.name!r} given twice"
                )
            props.append(prop)
        else:
            raise PointCloudFormatError(f"PLY header line {line_no}: unknown keyword {key!r}")
    if fmt is None:
        raise PointCloudFormatError("PLY header: missing format line")
    vertex = next((e for e in elements if e.name == "vertex"), None)
    if vertex is None:
        raise PointCloudFormatError("PLY header: no vertex element")
    names = {p.name: p for p in vertex.properties}
    for axis in ("x", "y", "z"):
        if axis not in names:
            raise PointCloudFormatError(f"PLY header: vertex element has no property {axis!r}")
    lists = [p.name for p in vertex.properties if p.count_type is not None]
    if lists:
        raise PointCloudFormatError(
            f"PLY header: vertex list property {lists[0]!r} is not supported"
        )
    check_point_count(vertex.count, max_points, "PLY header: element vertex")
    return PlyHeader(fmt, elements, pos, origin)


# ---------------------------------------------------------------------------------------------
# Reading


def read_ply(path: str | os.PathLike[str], max_points: int) -> LoadedCloud:
    """Read the vertex element of a PLY file into a PointCloud."""
    with open(path, "rb") as f:
        head, file_size = read_head(f, "PLY")
        header = parse_header(head, max_points)
        f.seek(header.data_offset)
        left = file_size - header.data_offset
        if header.format == "ascii":
            vertex = _read_ascii(f, header)
        else:
            vertex = _read_binary(f, header, left)
    return _assemble(header, vertex)


def _row_dtype(element: PlyElement, endian: str) -> np.dtype[Any]:
    return np.dtype([(f"p{i}", endian + p.type) for i, p in enumerate(element.properties)])


def _read_binary(f: BinaryIO, header: PlyHeader, left: int) -> dict[str, NDArray[Any]]:
    endian = FORMATS[header.format]
    vertex: dict[str, NDArray[Any]] = {}
    for element in header.elements:
        if element.has_lists:
            # A list element's size is known only by walking it; it is never kept.
            left -= _skip_list_element(f, element, endian, left)
            continue
        row = _row_dtype(element, endian)
        need = element.count * row.itemsize
        if need > left:
            raise PointCloudFormatError(
                f"PLY binary data truncated: element {element.name!r} needs {need} bytes, "
                f"{left} left"
            )
        buf = read_exact(f, need, f"PLY element {element.name!r}")
        left -= need
        if element.name == "vertex":
            table = np.frombuffer(buf, dtype=row, count=element.count)
            for i, p in enumerate(element.properties):
                vertex[p.name] = table[f"p{i}"].astype(np.dtype(p.type))
    if left:
        raise PointCloudFormatError(
            f"PLY binary data: {left} trailing bytes after the last element"
        )
    return vertex


_STRUCT_CODE = {"i1": "b", "u1": "B", "i2": "h", "u2": "H", "i4": "i", "u4": "I"}


@dataclass(frozen=True)
class _ListLayout:
    """Where the list lengths of one row sit, and how long the row is."""

    end: int
    lengths: list[tuple[int, int]]  # (offset of the length in the buffer, length)


def _skip_list_element(f: BinaryIO, element: PlyElement, endian: str, left: int) -> int:
    """Walk a binary element with list properties; returns the bytes it takes."""
    if element.count > left:  # every row takes at least one byte
        raise PointCloudFormatError(
            f"PLY binary data truncated: element {element.name!r} claims {element.count} rows "
            f"in {left} bytes"
        )
    if element.count == 0:
        return 0
    start = f.tell()
    buf = f.read(left)
    props = element.properties
    length_structs = {
        p.name: struct.Struct(endian + _STRUCT_CODE[p.count_type]) for p in props if p.count_type
    }

    def walk_row(pos: int) -> _ListLayout:
        lengths = []
        for p in props:
            item = np.dtype(p.type).itemsize
            if p.count_type is None:
                pos += item
                continue
            length_of = length_structs[p.name]
            if pos + length_of.size > len(buf):
                raise PointCloudFormatError(
                    f"PLY binary data truncated inside element {element.name!r}"
                )
            (length,) = length_of.unpack_from(buf, pos)
            if length < 0:
                raise PointCloudFormatError(
                    f"PLY element {element.name!r}: negative list length {length}"
                )
            lengths.append((pos, length))
            pos += length_of.size + length * item
        return _ListLayout(pos, lengths)

    # Fast path: meshes usually keep one list length throughout (triangles). Check that with
    # numpy at every row's length positions; walk row by row in Python only if it fails.
    first = walk_row(0)
    total = first.end * element.count
    if total <= len(buf):
        rows = np.frombuffer(buf, dtype=np.uint8, count=total).reshape(element.count, first.end)
        listed = [p for p in props if p.count_type is not None]
        uniform = True
        for p, (offset, length) in zip(listed, first.lengths, strict=True):
            dtype = np.dtype(endian + str(p.count_type))
            got = np.ascontiguousarray(rows[:, offset : offset + dtype.itemsize]).view(dtype)
            if not (got == length).all():
                uniform = False
                break
        if uniform:
            f.seek(start + total)
            return total
    pos = 0
    for _ in range(element.count):
        pos = walk_row(pos).end
        if pos > len(buf):
            raise PointCloudFormatError(
                f"PLY binary data truncated inside element {element.name!r}"
            )
    f.seek(start + pos)
    return pos


def _read_ascii(f: BinaryIO, header: PlyHeader) -> dict[str, NDArray[Any]]:
    tokens = f.read().split()
    pos = 0
    vertex: dict[str, NDArray[Any]] = {}
    for element in header.elements:
        if element.has_lists:
            for _ in range(element.count):
                for p in element.properties:
                    if pos >= len(tokens):
                        raise PointCloudFormatError(
                            f"PLY ascii data truncated inside element {element.name!r}"
                        )
                    if p.count_type is None:
                        pos += 1
                        continue
                    try:
                        length = int(tokens[pos])
                    except ValueError:
                        raise PointCloudFormatError(
                            f"PLY ascii data: bad list length {tokens[pos]!r} in {element.name!r}"
                        ) from None
                    if length < 0:
                        raise PointCloudFormatError(
                            f"PLY ascii data: negative list length in {element.name!r}"
                        )
                    pos += 1 + length
            if pos > len(tokens):
                raise PointCloudFormatError(
                    f"PLY ascii data truncated inside element {element.name!r}"
                )
            continue
        width = len(element.properties)
        need = element.count * width
        if pos + need > len(tokens):
            raise PointCloudFormatError(
                f"PLY ascii data truncated: element {element.name!r} needs {need} values, "
                f"{len(tokens) - pos} left"
            )
        if element.name == "vertex":
            table = np.array(tokens[pos : pos + need], dtype=np.bytes_).reshape(-1, width)
            for i, p in enumerate(element.properties):
                vertex[p.name] = _parse_ascii(table[:, i], p)
        pos += need
    if pos != len(tokens):
        raise PointCloudFormatError(
            f"PLY ascii data: {len(tokens) - pos} trailing values after the last element"
        )
    return vertex


def _parse_ascii(text: NDArray[np.bytes_], prop: PlyProperty) -> NDArray[Any]:
    target = np.dtype(prop.type)
    return parse_ascii_numbers(text, target, "PLY ascii data", f"property {prop.name!r}", prop.type)


def _assemble(header: PlyHeader, vertex: dict[str, NDArray[Any]]) -> LoadedCloud:
    frame = localise([vertex["x"], vertex["y"], vertex["z"]], recorded_origin=header.origin)
    element = next(e for e in header.elements if e.name == "vertex")
    fields: dict[str, NDArray[Any]] = {}
    colour = [vertex.get(c) for c in ("red", "green", "blue")]
    is_rgb = all(c is not None and c.dtype == np.uint8 for c in colour)
    for p in element.properties:
        name = p.name
        if name in ("x", "y", "z"):
            continue
        if is_rgb and name in ("red", "green", "blue"):
            if name == "red":
                fields["rgb"] = np.stack([vertex["red"], vertex["green"], vertex["blue"]], axis=1)
            continue
        if name.startswith("scalar_") and len(name) > 7:
            # CloudCompare names its scalar fields "scalar_<name>".
            bare = name[7:]
            if bare not in vertex and bare not in ("x", "y", "z", "rgb"):
                name = bare
        if name in fields:
            raise PointCloudFormatError(f"PLY: two properties both give field {name!r}")
        fields[name] = vertex[p.name]
    cloud = PointCloud(frame.points, fields, frame.origin, width=len(frame.points), height=1)
    return LoadedCloud(cloud, [p.name for p in element.properties], "ply")


# ---------------------------------------------------------------------------------------------
# Writing


def _properties_for(cloud: PointCloud) -> list[tuple[str, NDArray[Any]]]:
    where = "PLY write"
    check_field_names(cloud, where)
    check_numeric_fields(cloud, where)
    check_rgb_field(cloud, where)
    props: list[tuple[str, NDArray[Any]]] = []
    if np.any(cloud.origin != 0.0):
        absolute = cloud.absolute()
        props += [(axis, absolute[:, i]) for i, axis in enumerate("xyz")]
    else:
        props += [(axis, cloud.points[:, i]) for i, axis in enumerate("xyz")]
    for name, values in cloud.fields.items():
        arr = np.asarray(values)
        if name == "rgb":
            props += [(c, arr[:, i]) for i, c in enumerate(("red", "green", "blue"))]
            continue
        columns = (
            [(name, arr)]
            if arr.ndim == 1
            else [(f"{name}_{j}", arr[:, j]) for j in range(arr.shape[1])]
        )
        for col_name, col in columns:
            props.append((col_name, _ply_column(col_name, col)))
    names = [n for n, _ in props]
    dup = next((n for n in names if names.count(n) > 1), None)
    if dup is not None:
        raise PointCloudFormatError(f"PLY write: two fields both become property {dup!r}")
    return props


def _ply_column(name: str, col: NDArray[Any]) -> NDArray[Any]:
    """Cast to a type PLY has, refusing anything that would lose values."""
    if col.dtype.kind == "b":
        return col.astype(np.uint8)
    if col.dtype == np.float16:
        return col.astype(np.float32)
    if col.dtype.itemsize == 8 and col.dtype.kind in "iu":
        # PLY has no 64-bit integers; narrow only when every value fits.
        narrow = np.dtype(col.dtype.kind + "4")
        info = np.iinfo(narrow)
        if len(col) and (col.min() < info.min or col.max() > info.max):
            raise PointCloudFormatError(
                f"PLY write: field {name!r} ({col.dtype}) has values beyond 32 bits; PLY has no "
                "64-bit integers"
            )
        return col.astype(narrow)
    return col


def write_ply(path: str | os.PathLike[str], cloud: PointCloud) -> None:
    """Write ``cloud`` as binary little-endian PLY with one vertex element.

    Coordinates are float when the origin is zero, else absolute double (with the origin in a
    header comment). ``rgb`` (N, 3) uint8 becomes uchar red, green, blue; (N, K) fields become
    properties ``<name>_0`` .. ``<name>_<K-1>``; 64-bit integers are narrowed when they fit.
    """
    props = _properties_for(cloud)
    lines = ["ply", "format binary_little_endian 1.0", "comment written by TubeWatch"]
    if np.any(cloud.origin != 0.0):
        lines.append("comment " + format_origin_comment(cloud.origin))
    lines.append(f"element vertex {len(cloud)}")
    for name, col in props:
        lines.append(f"property {_WRITE_TYPE[col.dtype.str[1:]]} {name}")
    lines.append("end_header")
    header = ("\n".join(lines) + "\n").encode("ascii")
    record = np.dtype([(f"p{i}", "<" + col.dtype.str[1:]) for i, (_, col) in enumerate(props)])
    table = np.empty(len(cloud), dtype=record)
    for i, (_, col) in enumerate(props):
        table[f"p{i}"] = col

    def write(f: BinaryIO) -> None:
        f.write(header)
        f.write(table.tobytes())

    atomic_write(Path(path), write)
