"""What every format module shares: the error class, limits, the local origin and colour packing.

Coordinates come out of every reader *local*: float32 points plus a float64 origin, because
float32 has a step of about 1 mm at 10 km (types.py). The origin is chosen here, once, by the
same rule for every format, so a file read twice gives the same split.
"""

from __future__ import annotations

import os
import re
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
from numpy.typing import NDArray

from tubewatch.scan.types import PointCloud

DEFAULT_MAX_POINTS = 50_000_000
"""A file claiming more points than this is refused before anything is allocated."""

HEADER_LIMIT_BYTES = 64 * 1024
"""PCD and PLY headers must end within this many bytes (a header is never this long)."""

LOCAL_REACH_LIMIT_M = 1000.0
"""Coordinates within this distance of zero keep origin zero: float32 has a step of
0.06 mm at 1 km, well inside the millimetre the method needs."""

ORIGIN_COMMENT = "tubewatch origin"
"""PCD and PLY header comment ``tubewatch origin X Y Z`` recording the writer's local origin,
so that a cloud written with a non-zero origin reads back with the same split."""


class PointCloudFormatError(ValueError):
    """A point-cloud file (or a cloud to be written) is malformed; the message names the problem."""


@dataclass(frozen=True, eq=False)
class LoadedCloud:
    """What a format reader returns: the cloud and the field names as the file spells them."""

    cloud: PointCloud
    file_fields: list[str]
    format: str


@dataclass(frozen=True, eq=False)
class LocalFrame:
    """Local float32 points (N, 3) and the float64 origin (3,) that places them."""

    points: NDArray[np.float32]
    origin: NDArray[np.float64]


def check_point_count(count: int, max_points: int, where: str) -> None:
    """Refuse absurd or over-limit point counts before any allocation."""
    if count < 0:
        raise PointCloudFormatError(f"{where}: negative point count {count}")
    if count > max_points:
        raise PointCloudFormatError(
            f"{where}: {count} points exceed the limit of {max_points} points (max_points)"
        )


def _reach(lo: NDArray[np.float64], hi: NDArray[np.float64], origin: NDArray[np.float64]) -> float:
    return float(np.max(np.maximum(np.abs(lo - origin), np.abs(hi - origin))))


def localise(
    columns: Sequence[NDArray[Any]],
    base: NDArray[np.float64] | None = None,
    recorded_origin: NDArray[np.float64] | None = None,
) -> LocalFrame:
    """Split absolute coordinates ``base + columns`` into float32 local points and an origin.

    columns: three (N,) arrays x, y, z (any real dtype), metres, relative to ``base``.
    base: (3,) float64 shift already taken out of the columns (LAS offsets); default zero.
    recorded_origin: (3,) origin stored in the file by a writer, used when it keeps precision.

    The origin is the recorded one if it is as good as the rule's; else zero when every finite
    point lies within LOCAL_REACH_LIMIT_M of zero; else the bounding-box centre rounded to
    whole metres (so that re-centring float32 input is exact).
    """
    base64 = np.zeros(3) if base is None else np.asarray(base, dtype=np.float64)
    finite = np.isfinite(columns[0]) & np.isfinite(columns[1]) & np.isfinite(columns[2])
    lo = np.zeros(3)
    hi = np.zeros(3)
    if finite.any():
        every = bool(finite.all())
        for i, col in enumerate(columns):
            sel = col if every else col[finite]
            lo[i] = float(sel.min()) + base64[i]
            hi[i] = float(sel.max()) + base64[i]
    zero = np.zeros(3)
    rule = zero if _reach(lo, hi, zero) <= LOCAL_REACH_LIMIT_M else np.round((lo + hi) / 2.0)
    origin = rule
    if recorded_origin is not None:
        rec = np.asarray(recorded_origin, dtype=np.float64).reshape(3)
        if np.isfinite(rec).all() and _reach(lo, hi, rec) <= max(
            LOCAL_REACH_LIMIT_M, _reach(lo, hi, rule)
        ):
            origin = rec
    shift = base64 - origin
    n = len(columns[0])
    points = np.empty((n, 3), dtype=np.float32)
    with np.errstate(over="ignore", invalid="ignore"):
        for i, col in enumerate(columns):
            if shift[i] == 0.0:
                # The common case (float32 file, zero origin) stays a plain copy: exact and fast.
                points[:, i] = col
            else:
                points[:, i] = col.astype(np.float64) + shift[i]
    # A finite input that overflows float32 (a damaged LAS scale, 1e39 in a F8 file) is an error.
    if np.count_nonzero(np.isfinite(points).all(axis=1)) != np.count_nonzero(finite):
        raise PointCloudFormatError(
            f"coordinates span {lo} .. {hi} m: beyond what float32 can hold (bad scale or data?)"
        )
    return LocalFrame(points=points, origin=origin)


def parse_origin_comment(text: str) -> NDArray[np.float64] | None:
    """The origin from a ``tubewatch origin X Y Z`` comment body, None for any other comment."""
    body = text.strip()
    if not body.startswith(ORIGIN_COMMENT):
        return None
    parts = body[len(ORIGIN_COMMENT) :].split()
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise PointCloudFormatError(
            f"header comment {body!r}: origin is not three numbers"
        ) from None
    if len(values) != 3 or not all(np.isfinite(values)):
        raise PointCloudFormatError(f"header comment {body!r}: origin is not three finite numbers")
    return np.asarray(values, dtype=np.float64)


def format_origin_comment(origin: NDArray[np.float64]) -> str:
    """``tubewatch origin X Y Z`` with every digit of the float64 origin."""
    return ORIGIN_COMMENT + " " + " ".join(repr(float(v)) for v in origin)


def unpack_rgb(packed: NDArray[Any]) -> NDArray[np.uint8]:
    """(N,) packed colours (uint32 bits or float32 holding them) to (N, 3) uint8 r, g, b."""
    bits = np.ascontiguousarray(packed)
    bits = bits.view(np.uint32) if bits.dtype.itemsize == 4 else bits.astype(np.uint32)
    rgb = np.empty((len(bits), 3), dtype=np.uint8)
    rgb[:, 0] = (bits >> 16) & 0xFF
    rgb[:, 1] = (bits >> 8) & 0xFF
    rgb[:, 2] = bits & 0xFF
    return rgb


def pack_rgb(
    rgb: NDArray[np.uint8], alpha: NDArray[np.generic] | None = None
) -> NDArray[np.uint32]:
    """(N, 3) uint8 colours (and optional (N,) alpha) to PCL's packed uint32 a<<24|r<<16|g<<8|b."""
    c = rgb.astype(np.uint32)
    packed: NDArray[Any] = (c[:, 0] << 16) | (c[:, 1] << 8) | c[:, 2]
    if alpha is not None:
        packed = packed | (alpha.astype(np.uint32) << 24)
    return packed.astype(np.uint32)


_FIELD_NAME = re.compile(r"^[A-Za-z0-9_.\-]+$")


def check_field_names(cloud: PointCloud, where: str) -> None:
    """Refuse field names a file cannot hold (empty, spaces, clashing with x/y/z)."""
    for name in cloud.fields:
        if not _FIELD_NAME.match(name) or name == "_":
            raise PointCloudFormatError(
                f"{where}: field name {name!r} must be letters, digits, '_', '.' or '-'"
            )
        if name in ("x", "y", "z"):
            raise PointCloudFormatError(f"{where}: field {name!r} clashes with the coordinates")


def check_rgb_field(cloud: PointCloud, where: str) -> None:
    """A field named rgb must be (N, 3) uint8 to be stored as colour; alpha (N,) uint8."""
    rgb = cloud.fields.get("rgb")
    if rgb is not None and (rgb.dtype != np.uint8 or rgb.ndim != 2 or rgb.shape[1] != 3):
        raise PointCloudFormatError(
            f"{where}: field 'rgb' must be (N, 3) uint8 colours, got {rgb.dtype} {rgb.shape}"
        )
    alpha = cloud.fields.get("alpha")
    if rgb is not None and alpha is not None and (alpha.dtype != np.uint8 or alpha.ndim != 1):
        raise PointCloudFormatError(
            f"{where}: field 'alpha' beside 'rgb' must be (N,) uint8, "
            f"got {alpha.dtype} {alpha.shape}"
        )


def check_numeric_fields(cloud: PointCloud, where: str) -> None:
    """Every field must be a 1-D or 2-D array of booleans, integers or floats."""
    for name, values in cloud.fields.items():
        arr = np.asarray(values)
        if arr.dtype.kind not in "biuf":
            raise PointCloudFormatError(
                f"{where}: field {name!r} has dtype {arr.dtype}, not numeric"
            )
        if arr.ndim not in (1, 2) or (arr.ndim == 2 and arr.shape[1] < 1):
            raise PointCloudFormatError(
                f"{where}: field {name!r} must have shape (N,) or (N, K), got {arr.shape}"
            )


def current_umask() -> int:
    """The process's umask (read from /proc where it is shown, so no thread sees it change)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def atomic_write(path: Path, write: Callable[[BinaryIO], None]) -> None:
    """Write through a temporary file in the same folder, then rename over ``path``.

    A failure half-way leaves any file already at ``path`` untouched.
    """
    folder = path.parent if str(path.parent) else Path(".")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=folder)
    try:
        # mkstemp makes the file 0600; a file a user writes gets the mode their umask gives.
        os.fchmod(fd, 0o666 & ~current_umask())
        with os.fdopen(fd, "wb") as f:
            write(f)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def read_head(f: BinaryIO, kind: str) -> tuple[bytes, int]:
    """The first HEADER_LIMIT_BYTES of an open file (where its header must end) and the file's
    size in bytes; an empty file is refused, naming its ``kind`` ("PCD", "PLY")."""
    file_size = os.fstat(f.fileno()).st_size
    head = f.read(HEADER_LIMIT_BYTES)
    if not head:
        raise PointCloudFormatError(f"{kind} file is empty")
    return head, file_size


def read_exact(f: BinaryIO, size: int, what: str) -> bytes:
    """Read exactly ``size`` bytes or raise a truncation error naming ``what``."""
    data = f.read(size)
    if len(data) != size:
        raise PointCloudFormatError(f"{what} truncated: {len(data)} of {size} bytes")
    return data


def parse_ascii_numbers(
    text: NDArray[np.bytes_], target: np.dtype[Any], kind: str, name: str, type_name: str
) -> NDArray[Any]:
    """Tokens of an ASCII body (any shape) to numbers of ``target`` (native byte order).

    Floats go through float64 (overflow to inf is let through: the coordinate checks refuse
    it later); integers through int64 and are range-checked against ``target``. Errors read
    ``"<kind>: bad value for <name> (<type_name>): ..."``, e.g. ``kind="PCD ascii data"``,
    ``name="field 'z'"``, ``type_name="F4"``."""
    target = target.newbyteorder("=")
    try:
        if target.kind == "f":
            with np.errstate(over="ignore"):
                return text.astype(np.float64).astype(target)
        if target == np.uint64:
            return text.astype(np.uint64)
        wide = text.astype(np.int64)
    except (ValueError, OverflowError) as err:
        raise PointCloudFormatError(f"{kind}: bad value for {name} ({type_name}): {err}") from None
    info = np.iinfo(target)
    if wide.size and (wide.min() < info.min or wide.max() > info.max):
        raise PointCloudFormatError(f"{kind}: {name} has values outside {type_name} range")
    return wide.astype(target)
