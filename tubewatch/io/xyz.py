"""XYZ / ASCII point clouds: one point a line, as CloudCompare and survey software export.

    [//X,Y,Z,R,G,B,Intensity]      an optional header line of column names (// or # may lead)
    1.000 2.000 3.000 255 0 0 17   x y z first, then any number of scalar columns

Columns are separated by spaces or tabs, commas or semicolons (one kind per file, told from the
first data line); lines starting with ``#`` or ``//`` are comments; blank lines are skipped.
Columns after x, y, z are named by the header, else ``scalar_1``, ``scalar_2``, ...; red, green
and blue columns of whole numbers 0..255 become ``rgb`` (N, 3) uint8, the rest float32 fields.

Strict: the line count is checked against ``max_points`` before any array is made, every line
must have the same number of columns, and an error names the line and the fault.
"""

from __future__ import annotations

import io
import os
import re
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tubewatch.io._common import LoadedCloud, PointCloudFormatError, check_point_count, localise
from tubewatch.scan.types import PointCloud

MAX_LINE_BYTES = 4096
"""A data line is never this long; longer ones mean a binary file or a wrong format."""
SUFFIXES = ("xyz", "txt", "asc", "csv")
_RGB_NAMES = {"r": 0, "red": 0, "g": 1, "green": 1, "b": 2, "blue": 2}
_NAME = re.compile(r"[^a-z0-9_]+")


def _delimiter(line: str) -> str | None:
    for d in (",", ";", "\t"):
        if d in line:
            return None if d == "\t" else d
    return None


def _split(line: str, delimiter: str | None) -> list[str]:
    return [t for t in (line.split(delimiter) if delimiter else line.split()) if t.strip()]


def _is_number(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def _column_names(tokens: list[str], count: int, where: str) -> list[str]:
    names = [_NAME.sub("_", t.strip().lower()).strip("_") or f"scalar_{i}" for i, t in
             enumerate(tokens)]  # fmt: skip
    if len(names) != count:
        raise PointCloudFormatError(
            f"{where}: the header names {len(names)} columns, the data has {count}"
        )
    if names[:3] != ["x", "y", "z"] and not {"x", "y", "z"} <= set(names):
        raise PointCloudFormatError(f"{where}: the header {tokens} has no x, y and z columns")
    if len(set(names)) != len(names):
        raise PointCloudFormatError(f"{where}: the header repeats a column name: {tokens}")
    return names


def read_xyz(path: str | os.PathLike[str], max_points: int) -> LoadedCloud:
    """Read an XYZ / ASCII file (see the module) into a PointCloud."""
    raw = Path(path).read_bytes()
    where = "XYZ file"  # callers name the path (an upload's is a temporary name)
    if b"\0" in raw[:65536]:
        raise PointCloudFormatError(f"{where} holds NUL bytes: a binary file, not ASCII points")
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as err:
        raise PointCloudFormatError(
            f"{where} is not text: byte {raw[err.start]:#04x} at offset {err.start}"
        ) from None
    # Before any array: count what could be points.
    check_point_count(text.count("\n") + 1, max_points, where)
    header: list[str] | None = None
    first_data = None
    rows: list[tuple[int, str]] = []
    for number, line in enumerate(text.splitlines(), start=1):
        if len(line) > MAX_LINE_BYTES:
            raise PointCloudFormatError(f"{where}, line {number}: longer than {MAX_LINE_BYTES}")
        stripped = line.strip()
        if not stripped:
            continue
        comment = stripped.startswith(("#", "//"))
        body = stripped.lstrip("#/").strip()
        if first_data is None:
            tokens = _split(body, _delimiter(body))
            if tokens and not all(_is_number(t) for t in tokens):
                if header is not None and not comment:
                    raise PointCloudFormatError(
                        f"{where}, line {number}: {tokens[0]!r} is not a number"
                    )
                if header is None and (not comment or len(tokens) >= 3):
                    header = tokens
                continue
            if comment:
                continue
            first_data = number
        elif comment:
            continue
        rows.append((number, stripped))
    if not rows:
        raise PointCloudFormatError(f"{where} holds no points")
    delimiter = _delimiter(rows[0][1])
    count = len(_split(rows[0][1], delimiter))
    if count < 3:
        raise PointCloudFormatError(
            f"{where}, line {rows[0][0]}: {count} columns; a point needs x, y and z"
        )
    check_point_count(len(rows), max_points, where)
    values = _parse(rows, delimiter, count, where)
    names = (
        _column_names(header, count, where)
        if header is not None
        else ["x", "y", "z", *(f"scalar_{i}" for i in range(1, count - 2))]
    )
    return _cloud(values, names, where)


def _parse(
    rows: list[tuple[int, str]], delimiter: str | None, count: int, where: str
) -> NDArray[np.float64]:
    body = "\n".join(line for _, line in rows)
    try:
        values = np.loadtxt(
            io.StringIO(body), delimiter=delimiter, comments=None, ndmin=2, dtype=np.float64
        )
        if values.shape == (len(rows), count):
            return values
    except ValueError:
        pass
    # Say which line is wrong, and how.
    for number, line in rows:
        tokens = _split(line, delimiter)
        if len(tokens) != count:
            raise PointCloudFormatError(
                f"{where}, line {number}: {len(tokens)} columns where the first point has {count}"
            )
        for token in tokens:
            if not _is_number(token):
                raise PointCloudFormatError(f"{where}, line {number}: {token!r} is not a number")
    raise PointCloudFormatError(f"{where}: could not be read as {count} numeric columns")


def _cloud(values: NDArray[np.float64], names: list[str], where: str) -> LoadedCloud:
    col = {n: values[:, i] for i, n in enumerate(names)}
    if not np.isfinite(values[:, [names.index(a) for a in "xyz"]]).any():
        raise PointCloudFormatError(f"{where}: no point has finite coordinates")
    frame = localise([col["x"], col["y"], col["z"]])
    fields: dict[str, NDArray[Any]] = {}
    rgb = [n for n in names if n in _RGB_NAMES]
    by_channel = {_RGB_NAMES[n]: n for n in rgb}
    if sorted(by_channel) == [0, 1, 2] and len(rgb) == 3:
        stacked = np.column_stack([col[by_channel[k]] for k in range(3)])
        whole = np.isfinite(stacked).all() and (stacked == np.round(stacked)).all()
        if whole and stacked.min() >= 0 and stacked.max() <= 255:
            fields["rgb"] = stacked.astype(np.uint8)
        else:
            rgb = []
    else:
        rgb = []
    for n in names:
        if n in ("x", "y", "z") or n in rgb:
            continue
        fields[n] = col[n].astype(np.float32)
    cloud = PointCloud(frame.points, fields, frame.origin, width=len(values))
    return LoadedCloud(cloud, names, "xyz")
