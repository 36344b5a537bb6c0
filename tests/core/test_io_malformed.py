"""Every kind of malformed input raises PointCloudFormatError with a message naming the problem.

Never a crash, a hang, a MemoryError or a silently empty cloud.
"""

from __future__ import annotations

import struct
import zipfile
from pathlib import Path

import numpy as np
import pytest

from tubewatch.io import PointCloudFormatError, read_point_cloud, write_point_cloud
from tubewatch.io import lzf as lzf_mod
from tubewatch.scan.types import PointCloud

HEADER = {
    "VERSION": "0.7",
    "FIELDS": "x y z intensity",
    "SIZE": "4 4 4 4",
    "TYPE": "F F F F",
    "COUNT": "1 1 1 1",
    "WIDTH": "3",
    "HEIGHT": "1",
    "VIEWPOINT": "0 0 0 1 0 0 0",
    "POINTS": "3",
}
POINTS = np.arange(12, dtype="<f4").reshape(3, 4)


def pcd_bytes(data: str = "binary", body: bytes | None = None, **changes: str | None) -> bytes:
    """A small valid PCD (3 points, x y z intensity) with header entries changed or removed."""
    header = {**HEADER, **changes}
    lines = [f"{k} {v}" for k, v in header.items() if v is not None]
    head = ("\n".join(["# .PCD v0.7", *lines, f"DATA {data}"]) + "\n").encode()
    if body is None:
        if data == "ascii":
            body = "".join(" ".join(f"{v:g}" for v in row) + "\n" for row in POINTS).encode()
        elif data == "binary":
            body = POINTS.tobytes()
        else:
            raw = POINTS.T.copy().tobytes()  # field by field
            block = lzf_mod.compress_reference(raw)
            body = struct.pack("<II", len(block), len(raw)) + block
    return head + body


def write(tmp_path: Path, content: bytes, name: str = "bad.pcd") -> Path:
    path = tmp_path / name
    path.write_bytes(content)
    return path


def assert_bad(tmp_path: Path, content: bytes, match: str, name: str = "bad.pcd") -> None:
    with pytest.raises(PointCloudFormatError, match=match):
        read_point_cloud(write(tmp_path, content, name))


@pytest.mark.parametrize("data", ["ascii", "binary", "binary_compressed"])
def test_the_template_is_valid(tmp_path: Path, data: str) -> None:
    cloud = read_point_cloud(write(tmp_path, pcd_bytes(data)))
    np.testing.assert_array_equal(cloud.points, POINTS[:, :3])
    np.testing.assert_array_equal(cloud.fields["intensity"], POINTS[:, 3])


# ---------------------------------------------------------------------------------------------
# PCD header


@pytest.mark.parametrize(
    ("changes", "match"),
    [
        ({"SIZE": "4 4 4"}, "SIZE has 3 entries for 4 FIELDS"),
        ({"TYPE": "F F F F F"}, "TYPE has 5 entries for 4 FIELDS"),
        ({"COUNT": "1 1"}, "COUNT has 2 entries for 4 FIELDS"),
        ({"SIZE": "4 4 four 4"}, "SIZE entry 'four' is not a non-negative integer"),
        ({"WIDTH": "3.0"}, "WIDTH '3.0' is not a non-negative integer"),
        ({"WIDTH": "-3"}, "WIDTH '-3' is not"),
        ({"POINTS": "3 3"}, "POINTS needs one value"),
        ({"WIDTH": "2"}, r"WIDTH 2 x HEIGHT 1 = 2 != POINTS 3"),
        ({"TYPE": "F F F X"}, "TYPE 'X' of field 'intensity' is not one of I, U, F"),
        ({"SIZE": "4 4 4 2"}, "unsupported TYPE F with SIZE 2 for field 'intensity'"),
        ({"TYPE": "F F F I", "SIZE": "4 4 4 3"}, "unsupported TYPE I with SIZE 3"),
        ({"COUNT": "1 1 1 0"}, "COUNT 0 of field 'intensity' is outside"),
        ({"COUNT": "1 1 1 99999999"}, "COUNT 99999999 .* outside"),
        ({"FIELDS": "x y w intensity"}, "FIELDS has no 'z'"),
        ({"FIELDS": "x y z x"}, "field 'x' appears twice"),
        ({"COUNT": "1 2 1 1"}, "field 'y' has COUNT 2"),
        ({"VIEWPOINT": "0 0 0 1 0 0"}, "VIEWPOINT must be 7 finite numbers"),
        ({"VIEWPOINT": "0 0 0 1 0 0 nan"}, "VIEWPOINT must be 7 finite numbers"),
        ({"VIEWPOINT": "0 0 0 1 0 0 a"}, "VIEWPOINT must be 7 finite numbers"),
        ({"VERSION": "0.9"}, "unsupported VERSION '0.9'"),
        ({"FIELDS": None}, "missing FIELDS"),
        ({"WIDTH": None, "POINTS": None}, "missing WIDTH, POINTS"),
        ({"FIELDS": ""}, "FIELDS is empty"),
        ({"POINTS": "1000000000000", "WIDTH": "1000000000000"}, "exceed the limit .*max_points"),
    ],
)
def test_bad_pcd_header(tmp_path: Path, changes: dict[str, str | None], match: str) -> None:
    assert_bad(tmp_path, pcd_bytes(**changes), match)  # type: ignore[arg-type]


def test_unknown_and_duplicate_keywords(tmp_path: Path) -> None:
    good = pcd_bytes()
    assert_bad(
        tmp_path, good.replace(b"HEIGHT 1\n", b"HEIGHT 1\nCOLOUR red\n"), "unknown keyword 'COLOUR'"
    )
    assert_bad(tmp_path, good.replace(b"HEIGHT 1\n", b"HEIGHT 1\nHEIGHT 1\n"), "HEIGHT given twice")
    assert_bad(
        tmp_path, good.replace(b"DATA binary", b"DATA zipped"), "DATA 'zipped' is not one of"
    )
    assert_bad(tmp_path, good.replace(b"DATA binary", b"DATA"), "DATA '' is not one of")


def test_missing_data_line_and_bounded_header(tmp_path: Path) -> None:
    head = pcd_bytes().split(b"DATA")[0]
    assert_bad(tmp_path, head, "missing DATA line")
    assert_bad(tmp_path, b"", "empty")
    # A header that never ends: refused after 64 KiB, however long the file.
    endless = b"# " + b"x" * 200_000 + b"\n" + pcd_bytes()
    assert_bad(tmp_path, endless, "no DATA line within the first 65536 bytes")
    assert_bad(tmp_path, b"\x00\xff\x10garbage\n" * 10, "not ASCII text")
    assert_bad(tmp_path, b"ply\nformat ascii 1.0\n", "unknown keyword 'ply'")


def test_old_header_without_viewpoint_or_version_or_count_reads(tmp_path: Path) -> None:
    content = pcd_bytes(VERSION=".5", VIEWPOINT=None, COUNT=None)
    assert len(read_point_cloud(write(tmp_path, content))) == 3
    content = pcd_bytes(VERSION=None)
    assert len(read_point_cloud(write(tmp_path, content))) == 3


def test_bad_origin_comment(tmp_path: Path) -> None:
    content = pcd_bytes().replace(b"# .PCD v0.7", b"# tubewatch origin 1 2")
    assert_bad(tmp_path, content, "origin is not three finite numbers")
    content = pcd_bytes().replace(b"# .PCD v0.7", b"# tubewatch origin 1 2 x")
    assert_bad(tmp_path, content, "origin is not three numbers")


# ---------------------------------------------------------------------------------------------
# PCD data


def test_binary_truncated_and_trailing(tmp_path: Path) -> None:
    good = pcd_bytes("binary")
    assert_bad(tmp_path, good[:-1], r"binary data truncated: 47 bytes for 3 points of 16 bytes")
    assert_bad(tmp_path, good + b"\x00" * 16, "16 trailing bytes after 3 points")
    # A header promising more points than the file holds: refused before any allocation.
    huge = pcd_bytes("binary", WIDTH="40000000", POINTS="40000000")
    assert_bad(tmp_path, huge, "truncated")


def test_ascii_truncated_trailing_and_bad_values(tmp_path: Path) -> None:
    good = pcd_bytes("ascii")
    rows = good.split(b"DATA ascii\n")[1].splitlines()
    head = good.split(b"DATA ascii\n")[0] + b"DATA ascii\n"
    assert rows
    long_rows = b"0.125 1.125 2.125 3.125\n4.125 5.125 6.125 7.125\n"
    assert_bad(tmp_path, head + long_rows, "ascii data truncated: 2 rows for 3 points")
    assert_bad(tmp_path, good + b"1 2 3 4\n", "1 trailing rows after 3 points")
    assert_bad(tmp_path, head + b"0 1 2\n4 5 6 7\n8 9 10 11\n", "row 1: 3 values, expected 4")
    assert_bad(tmp_path, head + b"0 1 2 3\n4 5 6 7\n8 9 ten 11\n", "bad value for field 'z'")
    huge = pcd_bytes("ascii", WIDTH="40000000", POINTS="40000000")
    assert_bad(tmp_path, huge, "ascii data truncated: .* bytes cannot hold 40000000 points")
    # Integer fields: not integers, out of range.
    ints = pcd_bytes("ascii", TYPE="F F F U", SIZE="4 4 4 1", body=b"0 0 0 1\n0 0 0 2\n0 0 0 256\n")
    assert_bad(tmp_path, ints, "field 'intensity' has values outside U1 range")
    ints = pcd_bytes("ascii", TYPE="F F F I", SIZE="4 4 4 2", body=b"0 0 0 1\n0 0 0 2.5\n0 0 0 1\n")
    assert_bad(tmp_path, ints, "bad value for field 'intensity' .I2.")
    # Blank lines are tolerated, as PCL does.
    spaced = head + b"\n0 1 2 3\n\n4 5 6 7\r\n8 9 10 11\n\n"
    np.testing.assert_array_equal(read_point_cloud(write(tmp_path, spaced)).points, POINTS[:, :3])


def compressed_body(block: bytes, uncompressed: int, compressed: int | None = None) -> bytes:
    return (
        struct.pack("<II", len(block) if compressed is None else compressed, uncompressed) + block
    )


def test_compressed_sizes_are_checked_before_decompressing(tmp_path: Path) -> None:
    raw = POINTS.T.copy().tobytes()
    block = lzf_mod.compress_reference(raw)

    def pcd(body: bytes) -> bytes:
        return pcd_bytes("binary_compressed", body=body)

    assert_bad(
        tmp_path,
        pcd(compressed_body(block, 47)),
        "uncompressed size 47 does not match 3 points x 16 bytes = 48",
    )
    assert_bad(tmp_path, pcd(compressed_body(block, 2**32 - 1)), "uncompressed size 4294967295")
    assert_bad(
        tmp_path,
        pcd(compressed_body(block, 48, len(block) + 1)),
        "compressed size .* exceeds the .* bytes left",
    )
    assert_bad(tmp_path, pcd(compressed_body(block, 48)[:-3]), "exceeds .* left in the file")
    assert_bad(tmp_path, pcd(b"\x01\x00\x00"), "truncated: 3 bytes where the 8-byte size header")
    assert_bad(tmp_path, pcd(compressed_body(b"", 48)), "compressed size 0 for non-empty data")
    assert_bad(
        tmp_path, pcd(compressed_body(block, 48) + b"\x00\x00junk"), "non-zero trailing bytes"
    )
    # PCL pads with zero bytes: accepted.
    padded = read_point_cloud(write(tmp_path, pcd(compressed_body(block, 48) + bytes(4000))))
    np.testing.assert_array_equal(padded.points, POINTS[:, :3])
    # A claim no LZF block can expand to is refused before the output is allocated.
    big = pcd_bytes(
        "binary_compressed",
        WIDTH="1000000",
        POINTS="1000000",
        body=compressed_body(block, 16_000_000),
    )
    assert_bad(tmp_path, big, "cannot expand to the claimed 16000000 bytes")


@pytest.mark.parametrize(
    ("block", "match"),
    [
        (bytes([0x20, 0x05]) + bytes(46), "back reference before the start"),
        (bytes([0x01, 1, 2, 0x20, 0x09]), "back reference before the start"),
        (bytes([0x1F]) + bytes(32) + bytes([0x1F]) + bytes(32), "overruns the claimed size of 48"),
        (bytes([0x00, 1, 0xE0, 0xFF, 0x00]), "overruns the claimed size"),
        (bytes([0x1F]) + bytes(20), "truncated: literal run of 32 bytes"),
        (bytes([0x00, 1, 0xE0]), "truncated inside a back reference"),
        (bytes([0x00, 1, 0x20]), "truncated inside a back reference"),
        (bytes([0x0F]) + bytes(16), "decompresses to 16 bytes, header claims 48"),
    ],
)
def test_corrupt_lzf_block(tmp_path: Path, block: bytes, match: str) -> None:
    content = pcd_bytes("binary_compressed", body=compressed_body(block, 48))
    assert_bad(tmp_path, content, match)
    # Both decoders agree that it is bad, and say why in the same words.
    with pytest.raises(PointCloudFormatError, match=match):
        lzf_mod.decompress_reference(block, 48)
    with pytest.raises(PointCloudFormatError, match=match):
        lzf_mod.decompress(block, 48)


def test_padding_fields_and_counts_and_types(tmp_path: Path) -> None:
    """Any field order, `_` padding, COUNT > 1 and every I/U/F size, in all three DATA kinds."""
    n = 4
    rng = np.random.default_rng(0)
    cols = {
        "_": rng.integers(0, 255, (n, 3)).astype("<u1"),
        "z": rng.normal(size=n).astype("<f8"),
        "hist": rng.normal(size=(n, 5)).astype("<f4"),
        "x": rng.normal(size=n).astype("<f4"),
        "ring": rng.integers(0, 60000, n).astype("<u2"),
        "y": rng.normal(size=n).astype("<f4"),
        "t": rng.integers(-(2**62), 2**62, n).astype("<i8"),
        "c": rng.integers(-100, 100, n).astype("<i1"),
        "u": rng.integers(0, 2**32, n).astype("<u4"),
    }

    def header(data: str) -> bytes:
        counts = [1 if a.ndim == 1 else a.shape[1] for a in cols.values()]
        kinds = {"f": "F", "i": "I", "u": "U"}
        lines = [
            "FIELDS " + " ".join(cols),
            "SIZE " + " ".join(str(a.dtype.itemsize) for a in cols.values()),
            "TYPE " + " ".join(kinds[a.dtype.kind] for a in cols.values()),
            "COUNT " + " ".join(map(str, counts)),
            f"WIDTH {n}", "HEIGHT 1", f"POINTS {n}", f"DATA {data}",
        ]  # fmt: skip
        return ("\n".join(lines) + "\n").encode()

    record = np.dtype([(f"f{i}", a.dtype, a.shape[1:]) for i, a in enumerate(cols.values())])
    table = np.empty(n, record)
    for i, a in enumerate(cols.values()):
        table[f"f{i}"] = a
    raw = b"".join(a.tobytes() for a in cols.values())
    block = lzf_mod.compress_reference(raw)
    text = "".join(
        " ".join(str(v) for a in cols.values() for v in np.atleast_1d(a[i]).tolist()) + "\n"
        for i in range(n)
    )
    for content in (
        header("binary") + table.tobytes(),
        header("binary_compressed") + compressed_body(block, len(raw)),
        header("ascii") + text.encode(),
    ):
        cloud = read_point_cloud(write(tmp_path, content))
        np.testing.assert_array_equal(cloud.points[:, 0], cols["x"])
        np.testing.assert_array_equal(cloud.points[:, 2], cols["z"].astype(np.float32))
        assert list(cloud.fields) == ["hist", "ring", "t", "c", "u"]
        for name in cloud.fields:
            np.testing.assert_array_equal(cloud.fields[name], cols[name], err_msg=name)
            assert cloud.fields[name].dtype == cols[name].dtype.newbyteorder("=")


def test_packed_colour_variants(tmp_path: Path) -> None:
    """rgb as F4 or U4, rgba with alpha, and PCL's ascii habit of writing the bits as integers."""
    bits = np.array([0x00FF0010, 0xFF010203, 0x7F808182], dtype="<u4")
    want = np.array([[255, 0, 16], [1, 2, 3], [128, 129, 130]], np.uint8)
    xyz = np.zeros((3, 3), "<f4")
    for type_ in ("F", "U"):
        for name in ("rgb", "rgba"):
            table = np.empty(3, [("p", "<f4", 3), ("c", "<u4")])
            table["p"], table["c"] = xyz, bits
            content = pcd_bytes("binary", body=table.tobytes(), FIELDS=f"x y z {name}",
                                TYPE=f"F F F {type_}")  # fmt: skip
            cloud = read_point_cloud(write(tmp_path, content))
            np.testing.assert_array_equal(cloud.fields["rgb"], want)
            if name == "rgba":
                np.testing.assert_array_equal(cloud.fields["alpha"], [0, 255, 127])
    ascii_body = b"".join(b"0 0 0 %d\n" % b for b in bits.tolist())
    content = pcd_bytes("ascii", body=ascii_body, FIELDS="x y z rgb")
    np.testing.assert_array_equal(read_point_cloud(write(tmp_path, content)).fields["rgb"], want)
    # A float written as a float (as some tools do) is taken for its bits too.
    floats = bits.view("<f4")
    ascii_body = b"".join(b"0 0 0 %s\n" % repr(float(f)).encode() for f in floats[:1])
    content = pcd_bytes("ascii", body=ascii_body, FIELDS="x y z rgb", WIDTH="1", POINTS="1")
    np.testing.assert_array_equal(
        read_point_cloud(write(tmp_path, content)).fields["rgb"], want[:1]
    )
    clash = pcd_bytes("binary", body=bytes(3 * 20), FIELDS="x y z rgb rgba", SIZE="4 4 4 4 4",
                      TYPE="F F F U U", COUNT="1 1 1 1 1")  # fmt: skip
    assert_bad(tmp_path, clash, "both give field 'rgb'")


# ---------------------------------------------------------------------------------------------
# PLY

PLY_HEAD = """ply
format {fmt} 1.0
comment made by hand
element vertex 3
property float x
property float y
property float z
property uchar intensity
{extra}end_header
"""


def ply_bytes(
    fmt: str = "binary_little_endian", extra: str = "", body: bytes | None = None
) -> bytes:
    head = PLY_HEAD.format(fmt=fmt, extra=extra).encode()
    if body is None:
        if fmt == "ascii":
            body = b"0 1 2 3\n4 5 6 7\n8 9 10 11\n"
        else:
            end = "<" if fmt == "binary_little_endian" else ">"
            table = np.empty(3, [("p", end + "f4", 3), ("i", "u1")])
            table["p"] = POINTS[:, :3]
            table["i"] = [3, 7, 11]
            body = table.tobytes()
    return head + body


@pytest.mark.parametrize("fmt", ["ascii", "binary_little_endian", "binary_big_endian"])
def test_ply_template_and_faces_are_skipped(tmp_path: Path, fmt: str) -> None:
    cloud = read_point_cloud(write(tmp_path, ply_bytes(fmt), "ok.ply"))
    np.testing.assert_array_equal(cloud.points, POINTS[:, :3])
    np.testing.assert_array_equal(cloud.fields["intensity"], [3, 7, 11])
    end = "<" if fmt == "binary_little_endian" else ">"

    def faces(rows: list[list[int]]) -> bytes:
        if fmt == "ascii":
            return b"".join((" ".join(map(str, [len(r), *r, 9])) + "\n").encode() for r in rows)
        return b"".join(struct.pack(f"{end}B{len(r)}iB", len(r), *r, 9) for r in rows)

    extra = "element face {}\nproperty list uchar int vertex_indices\nproperty uchar flags\n"
    for rows in ([[0, 1, 2], [2, 1, 0]], [[0, 1, 2], [0, 1, 2, 0], [1]]):  # uniform, mixed
        content = ply_bytes(fmt, extra.format(len(rows))) + faces(rows)
        cloud = read_point_cloud(write(tmp_path, content, "mesh.ply"))
        np.testing.assert_array_equal(cloud.points, POINTS[:, :3])
        assert list(cloud.fields) == ["intensity"]
        content = ply_bytes(fmt, extra.format(len(rows))) + faces(rows)[:-2]
        assert_bad(tmp_path, content, "truncated", "mesh.ply")
    # A face element before the vertex element is walked over correctly too.
    head = ("ply\nformat " + fmt + " 1.0\n" + extra.format(1) + PLY_HEAD.split("\n", 2)[2]).format(
        extra=""
    )
    content = head.encode() + faces([[0, 1, 2, 0]]) + ply_bytes(fmt).split(b"end_header\n")[1]
    np.testing.assert_array_equal(
        read_point_cloud(write(tmp_path, content, "first.ply")).points, POINTS[:, :3]
    )


@pytest.mark.parametrize(
    ("content", "match"),
    [
        (b"plyx\n", "does not start with 'ply'"),
        (b"", "PLY file is empty"),
        (
            ply_bytes().replace(b"binary_little_endian 1.0", b"binary_middle_endian 1.0"),
            "unsupported format",
        ),
        (ply_bytes().replace(b"1.0", b"2.0"), "unsupported format"),
        (ply_bytes().replace(b"format binary_little_endian 1.0\n", b""), "missing format"),
        (ply_bytes().split(b"end_header")[0], "missing end_header"),
        (b"ply\nformat ascii 1.0\n" + b"comment " + b"x" * 70_000 + b"\n", "no end_header within"),
        (ply_bytes().replace(b"comment", b"remark"), "unknown keyword 'remark'"),
        (ply_bytes().replace(b"float z", b"float128 z"), "unknown property type 'float128'"),
        (ply_bytes().replace(b"float z", b"float w"), "no property 'z'"),
        (ply_bytes().replace(b"element vertex 3", b"element point 3"), "no vertex element"),
        (ply_bytes().replace(b"element vertex 3", b"element vertex -3"), "bad element line"),
        (ply_bytes().replace(b"element vertex 3", b"element vertex 99999999999"), "max_points"),
        (ply_bytes(extra="property float x\n"), "property 'x' given twice"),
        (ply_bytes(extra="property list uchar float x2\n"), "vertex list property 'x2'"),
        (ply_bytes(extra="property list float int x2\n"), "list count type 'float'"),
        (
            ply_bytes().replace(b"comment made by hand\n", b"property float q\n"),
            "property before any element",
        ),
        (ply_bytes()[:-1], r"truncated: element 'vertex' needs 39 bytes, 38 left"),
        (ply_bytes() + b"\x00", "1 trailing bytes"),
        (ply_bytes("ascii")[:-4], "ascii data truncated"),
        (ply_bytes("ascii") + b"5\n", "1 trailing values"),
        (ply_bytes("ascii", body=b"0 1 2 3\n4 5 6 7\n8 9 ten 11\n"), "bad value for property 'z'"),
        (
            ply_bytes("ascii", body=b"0 1 2 3\n4 5 6 7\n8 9 10 300\n"),
            "'intensity' has values outside",
        ),
        (
            ply_bytes("ascii", "element face 1\nproperty list uchar int v\n") + b"x 1 2\n",
            "bad list length",
        ),
        (
            ply_bytes("ascii", "element face 1\nproperty list uchar int v\n") + b"3 1 2\n",
            "truncated inside element 'face'",
        ),
        (
            ply_bytes(extra="element face 9999\nproperty list uchar int v\n") + b"\x03",
            "claims 9999 rows in 1 bytes",
        ),
    ],
)
def test_bad_ply(tmp_path: Path, content: bytes, match: str) -> None:
    assert_bad(tmp_path, content, match, "bad.ply")


# ---------------------------------------------------------------------------------------------
# LAS / LAZ


@pytest.mark.parametrize("fmt", ["las", "laz"])
def test_bad_las(tmp_path: Path, fmt: str) -> None:
    cloud = PointCloud(np.random.default_rng(0).random((500, 3)).astype(np.float32))
    good = tmp_path / f"good.{fmt}"
    write_point_cloud(good, cloud)
    raw = good.read_bytes()
    cut = "LAS data truncated: 500 points of 20 bytes" if fmt == "las" else "chunk table offset"
    assert_bad(tmp_path, raw[: len(raw) // 2], cut, f"half.{fmt}")
    assert_bad(tmp_path, b"LASF" + bytes(50), "malformed: File is to small", f"short.{fmt}")
    assert_bad(tmp_path, b"not a las file at all" * 20, "Invalid file signature", f"junk.{fmt}")
    # The header's point count (legacy field at byte 107) claims more than is there.
    claim = bytearray(raw)
    struct.pack_into("<I", claim, 107, 4_000_000_000)
    assert_bad(tmp_path, bytes(claim), "4000000000 points exceed the limit", f"claim.{fmt}")
    struct.pack_into("<I", claim, 107, 600)
    cut = "LAS data truncated: 600 points" if fmt == "las" else "LAZ file is malformed"
    assert_bad(tmp_path, bytes(claim), cut, f"claim.{fmt}")
    # A VLR count far beyond the room for VLRs (laspy would loop over it for minutes).
    vlrs = bytearray(raw)
    struct.pack_into("<I", vlrs, 100, 3_000_000_000)
    assert_bad(tmp_path, bytes(vlrs), "3000000000 VLRs cannot fit", f"vlrs.{fmt}")


def test_laz_counts_that_would_abort_lazrs_are_refused(tmp_path: Path) -> None:
    """lazrs allocates chunk buffers and the chunk table up front; a failed allocation there
    aborts the whole process, so absurd counts must be refused before it is called."""
    cloud = PointCloud(np.random.default_rng(0).random((500, 3)).astype(np.float32))
    write_point_cloud(tmp_path / "good.laz", cloud)
    raw = (tmp_path / "good.laz").read_bytes()
    record = raw.index(b"laszip encoded") - 2 + 54  # the VLR's data follows its 54-byte header
    chunk = bytearray(raw)
    struct.pack_into("<I", chunk, record + 12, 3_500_000_000)
    assert_bad(tmp_path, bytes(chunk), "chunk size 3500000000 points is absurd", "chunk.laz")
    (points_at,) = struct.unpack_from("<I", raw, 96)
    (table,) = struct.unpack_from("<q", raw, points_at)
    chunks = bytearray(raw)
    struct.pack_into("<I", chunks, table + 4, 4_000_000_000)
    assert_bad(tmp_path, bytes(chunks), "claims 4000000000 chunks for 500 points", "chunks.laz")


# ---------------------------------------------------------------------------------------------
# NPZ


def npz_bytes(tmp_path: Path, **arrays: object) -> bytes:
    path = tmp_path / "make.npz"
    np.savez(path, **arrays)  # type: ignore[arg-type]
    return path.read_bytes()


def test_bad_npz(tmp_path: Path) -> None:
    pts = np.zeros((4, 3), np.float32)

    def bad(match: str, **arrays: object) -> None:
        assert_bad(tmp_path, npz_bytes(tmp_path, **arrays), match, "bad.npz")

    bad("no 'points' array", origin=np.zeros(3))
    bad(r"'points' must be \(N, 3\) floats", points=np.zeros((4, 2), np.float32))
    bad(r"'points' must be \(N, 3\) floats", points=np.zeros((4, 3), np.int32))
    bad("unknown array 'colour'", points=pts, colour=np.zeros(4))
    bad("'field_i' must be", points=pts, field_i=np.zeros(5))
    bad("'field_s' must be", points=pts, field_s=np.array(["a"] * 4))
    bad("Python objects", points=pts, field_o=np.array([None] * 4, dtype=object))
    bad("'origin' must be", points=pts, origin=np.zeros(2))
    bad("'origin' is not finite", points=pts, origin=np.array([np.nan, 0, 0]))
    bad("'width' must be an integer scalar", points=pts, width=np.zeros(2))
    bad(r"width 3 x height 1 != 4", points=pts, width=3, height=1)
    bad("empty name", points=pts, field_=np.zeros(4))
    assert_bad(tmp_path, b"PK\x03\x04 broken zip", "malformed", "bad.npz")
    assert_bad(tmp_path, b"", "malformed", "bad.npz")
    good = npz_bytes(tmp_path, points=np.zeros((1000, 3), np.float32))
    assert_bad(tmp_path, good[: len(good) - 100], "malformed", "bad.npz")
    with pytest.raises(PointCloudFormatError, match="max_points"):
        read_point_cloud(write(tmp_path, good, "big.npz"), max_points=999)


def test_npz_member_size_must_match_its_header(tmp_path: Path) -> None:
    """A .npy header claiming a billion points in a small member is refused from the header."""
    with zipfile.ZipFile(tmp_path / "lie.npz", "w") as zf:
        header = b"\x93NUMPY\x01\x00"
        text = b"{'descr': '<f4', 'fortran_order': False, 'shape': (1000000000, 3), }"
        text = text + b" " * (117 - len(text)) + b"\n"
        zf.writestr("points.npy", header + struct.pack("<H", len(text)) + text + bytes(12))
    with pytest.raises(PointCloudFormatError, match="max_points|header implies"):
        read_point_cloud(tmp_path / "lie.npz")
    with pytest.raises(PointCloudFormatError, match="header implies"):
        read_point_cloud(tmp_path / "lie.npz", max_points=2_000_000_000)


def test_missing_file_is_an_os_error(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError):
        read_point_cloud(tmp_path / "absent.pcd")
