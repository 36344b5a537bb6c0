"""LZF, the compression inside PCD ``binary_compressed`` data.

An LZF block is a sequence of tokens, each starting with a control byte ``c``:

- ``c < 32``: a literal run; the next ``c + 1`` bytes are copied to the output.
- otherwise a back reference: length ``L = c >> 5`` (if ``L == 7`` one more byte is added),
  offset ``o = (c & 31) << 8 | next byte``; ``L + 2`` bytes are copied from ``o + 1`` bytes
  back in the output, one at a time (so the source may overlap what is being written).

``decompress_reference`` and ``compress_reference`` are this module's own implementation and
the reference; ``decompress`` and ``compress`` use the ``lzf`` C extension (python-lzf) when it
is installed, which the tests check against the reference, and fall back to the reference.
Every error is a PointCloudFormatError naming what is wrong.
"""

from __future__ import annotations

import numpy as np

from tubewatch.io._common import PointCloudFormatError

try:  # the fast path; optional
    import lzf as _lzf
except ImportError:  # pragma: no cover - python-lzf is a declared dependency
    _lzf = None

MAX_LITERAL = 32
MAX_OFFSET = 8192
MAX_MATCH = 264  # 7 + 255 + 2
MAX_RATIO = 88
"""No LZF block expands more than 88-fold: the best token, 3 bytes, yields 264."""


def decompress_reference(data: bytes | bytearray | memoryview, size: int) -> bytearray:
    """Decompress one LZF block that must expand to exactly ``size`` bytes.

    Raises PointCloudFormatError for a token cut short, a back reference before the start of
    the output, output overrunning ``size``, or output shorter than ``size``.
    """
    src = bytes(data)
    n = len(src)
    out = bytearray(size)
    ip = 0
    op = 0
    while ip < n:
        ctrl = src[ip]
        ip += 1
        if ctrl < 32:
            run = ctrl + 1
            if ip + run > n:
                raise PointCloudFormatError(
                    f"LZF data truncated: literal run of {run} bytes at input byte {ip - 1} "
                    f"has only {n - ip} left"
                )
            if op + run > size:
                raise PointCloudFormatError(
                    f"LZF output overruns the claimed size of {size} bytes (at input byte {ip - 1})"
                )
            out[op : op + run] = src[ip : ip + run]
            ip += run
            op += run
            continue
        length = ctrl >> 5
        if length == 7:
            if ip >= n:
                raise PointCloudFormatError("LZF data truncated inside a back reference")
            length += src[ip]
            ip += 1
        if ip >= n:
            raise PointCloudFormatError("LZF data truncated inside a back reference")
        ref = op - (((ctrl & 0x1F) << 8) | src[ip]) - 1
        ip += 1
        length += 2
        if ref < 0:
            raise PointCloudFormatError(
                f"LZF back reference before the start of the output (at input byte {ip - 2})"
            )
        if op + length > size:
            raise PointCloudFormatError(
                f"LZF output overruns the claimed size of {size} bytes (at input byte {ip - 2})"
            )
        distance = op - ref
        if distance >= length:
            out[op : op + length] = out[ref : ref + length]
        else:
            # Overlapping copy: the output repeats its last `distance` bytes.
            pattern = bytes(out[ref:op])
            out[op : op + length] = (pattern * (length // distance + 1))[:length]
        op += length
    if op != size:
        raise PointCloudFormatError(f"LZF data decompresses to {op} bytes, header claims {size}")
    return out


def _match_candidates(buf: np.ndarray) -> np.ndarray:
    """For each position i, the latest earlier position with the same 3 bytes, or -1.

    (len - 2,) int64; found by sorting the 3-byte keys, so it costs numpy time, not Python.
    """
    n = len(buf)
    prev = np.full(max(n - 2, 0), -1, dtype=np.int64)
    if n < 3:
        return prev
    b = buf.astype(np.int32)
    keys = (b[:-2] << 16) | (b[1:-1] << 8) | b[2:]
    order = np.argsort(keys, kind="stable")
    sk = keys[order]
    same = sk[1:] == sk[:-1]
    prev[order[1:][same]] = order[:-1][same]
    far = np.arange(len(prev)) - prev > MAX_OFFSET
    prev[far] = -1
    return prev


def _emit_literals(out: bytearray, src: bytes, start: int, end: int) -> None:
    for s in range(start, end, MAX_LITERAL):
        run = min(MAX_LITERAL, end - s)
        out.append(run - 1)
        out += src[s : s + run]


def compress_reference(data: bytes | bytearray | memoryview) -> bytes:
    """Compress ``data`` into one LZF block (greedy, nearest earlier 3-byte match).

    Always succeeds; incompressible input grows by one byte in 32.
    """
    src = bytes(data)
    n = len(src)
    prev = _match_candidates(np.frombuffer(src, dtype=np.uint8))
    starts = np.flatnonzero(prev >= 0)
    out = bytearray()
    lit_start = 0
    k = 0  # index into `starts` of the next match candidate

    while k < len(starts):
        j = int(starts[k])
        p = int(prev[j])
        limit = min(MAX_MATCH, n - j)
        length = 3
        while length < limit and src[j + length] == src[p + length]:
            length += 1
        _emit_literals(out, src, lit_start, j)
        offset = j - p - 1
        code = length - 2
        if code < 7:
            out.append((code << 5) | (offset >> 8))
        else:
            out.append((7 << 5) | (offset >> 8))
            out.append(code - 7)
        out.append(offset & 0xFF)
        lit_start = j + length
        # Candidates inside the match are covered by it; jump past them.
        k = int(np.searchsorted(starts, lit_start))
    _emit_literals(out, src, lit_start, n)
    return bytes(out)


def decompress(data: bytes | bytearray | memoryview, size: int) -> bytes | bytearray:
    """Decompress one LZF block to exactly ``size`` bytes (the caller has bounded ``size``).

    Uses python-lzf when available; on any failure there, the reference decoder is run to
    name the problem, so both paths raise the same PointCloudFormatError.
    """
    if size > len(data) * MAX_RATIO:
        raise PointCloudFormatError(
            f"LZF block of {len(data)} bytes cannot expand to the claimed {size} bytes"
        )
    if _lzf is None or size == 0:
        return decompress_reference(data, size)
    out: bytes | None  # python-lzf has no type information
    try:
        out = _lzf.decompress(bytes(data), size)
    except ValueError:
        out = None
    if out is None or len(out) != size:
        decompress_reference(data, size)  # raises with the precise reason
        raise PointCloudFormatError("LZF data is corrupt")  # pragma: no cover - paths disagree
    return out


def compress(data: bytes | bytearray | memoryview) -> bytes:
    """Compress ``data`` into one LZF block (python-lzf when available, else the reference)."""
    raw = bytes(data)
    if _lzf is not None and raw:
        # Room for incompressible input: one control byte per 32 literals.
        out = _lzf.compress(raw, len(raw) + len(raw) // MAX_LITERAL + 16)
        if out is not None:
            return bytes(out)
    return compress_reference(raw)
