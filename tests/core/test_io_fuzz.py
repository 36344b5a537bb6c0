"""Damaged files either read or raise PointCloudFormatError: nothing else, and never hang.

Random byte flips, truncations and appended junk applied to small valid files of every format;
plus the reference LZF decoder against the C one on random input.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray

from tubewatch.io import PointCloudFormatError, read_point_cloud, write_point_cloud
from tubewatch.io import lzf as lzf_mod
from tubewatch.scan.types import PointCloud

# Deterministic so the suite gives the same answer every run; each test stays under seconds.
FUZZ = settings(
    max_examples=120,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow],
)

VARIANTS = {
    "ascii.pcd": ("pcd", "ascii"),
    "binary.pcd": ("pcd", "binary"),
    "compressed.pcd": ("pcd", "binary_compressed"),
    "binary.ply": ("ply", None),
    "cloud.npz": ("npz", None),
    "cloud.las": ("las", None),
    "cloud.laz": ("laz", None),
}


def small_cloud() -> PointCloud:
    rng = np.random.default_rng(0)
    n = 24
    points = rng.normal(size=(n, 3)).astype(np.float32)
    fields: dict[str, NDArray[Any]] = {
        "intensity": rng.integers(0, 4000, n).astype(np.uint16),
        "rgb": rng.integers(0, 256, (n, 3), dtype=np.uint8),
        "curvature": rng.random(n).astype(np.float32),
    }
    return PointCloud(points, fields, width=6, height=4)


@pytest.fixture(scope="module")
def originals(tmp_path_factory: pytest.TempPathFactory) -> dict[str, bytes]:
    folder = tmp_path_factory.mktemp("fuzz-originals")
    out: dict[str, bytes] = {}
    cloud = small_cloud()
    for name, (fmt, data) in VARIANTS.items():
        path = folder / name
        write_point_cloud(path, cloud, format=fmt, pcd_data=data or "binary")
        out[name] = path.read_bytes()
    # An ascii PLY with a face element, written by hand (we only write binary).
    head = (
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
        "property float z\nproperty uchar intensity\nelement face 1\n"
        "property list uchar int vertex_indices\nend_header\n"
    )
    out["ascii.ply"] = (head + "0 1 2 3\n4 5 6 7\n8 9 10 11\n3 0 1 2\n").encode()
    return out


@st.composite
def damage(draw: st.DrawFn, size: int) -> tuple[list[tuple[int, int]], int | None, bytes]:
    flips = draw(
        st.lists(st.tuples(st.integers(0, size - 1), st.integers(0, 255)), min_size=0, max_size=6)
    )
    cut = draw(st.none() | st.integers(0, size - 1))
    tail = draw(st.sampled_from([b"", b"", b"\x00", b"junk", b"\n1 2 3\n"]))
    return flips, cut, tail


def apply(raw: bytes, change: tuple[list[tuple[int, int]], int | None, bytes]) -> bytes:
    flips, cut, tail = change
    data = bytearray(raw)
    for pos, value in flips:
        data[pos] = value
    if cut is not None:
        del data[cut:]
    return bytes(data) + tail


def read_or_refuse(path: Path, original_points: int) -> None:
    try:
        cloud = read_point_cloud(path, max_points=1_000_000)
    except PointCloudFormatError as err:
        assert str(err), "an error must say what is wrong"
        return
    assert cloud.points.shape[1] == 3 and cloud.points.dtype == np.float32
    assert len(cloud) > 0, "a damaged file must not read as a silently empty cloud"
    assert len(cloud) <= max(original_points, 1_000_000)
    for name, values in cloud.fields.items():
        assert len(values) == len(cloud), name


def fuzz_one(tmp_path: Path, name: str, raw: bytes, data: st.DataObject) -> None:
    change = data.draw(damage(len(raw)))
    path = tmp_path / name
    path.write_bytes(apply(raw, change))
    read_or_refuse(path, 24)


@pytest.mark.parametrize("name", [*VARIANTS, "ascii.ply"])
@FUZZ
@given(data=st.data())
def test_damaged_files_read_or_raise(
    tmp_path_factory: pytest.TempPathFactory,
    originals: dict[str, bytes],
    name: str,
    data: st.DataObject,
) -> None:
    folder = tmp_path_factory.getbasetemp() / "fuzz"
    folder.mkdir(exist_ok=True)
    fuzz_one(folder, name, originals[name], data)


@settings(max_examples=300, deadline=None, derandomize=True)
@given(block=st.binary(max_size=80), size=st.integers(0, 300))
def test_lzf_decoders_agree_on_random_input(block: bytes, size: int) -> None:
    """Random input: the reference and the fast path both fail, or both give the same bytes."""
    try:
        ours: bytes | None = bytes(lzf_mod.decompress_reference(block, size))
    except PointCloudFormatError:
        ours = None
    try:
        fast: bytes | None = bytes(lzf_mod.decompress(block, size))
    except PointCloudFormatError:
        fast = None
    assert ours == fast


@settings(max_examples=150, deadline=None, derandomize=True)
@given(
    data=st.binary(max_size=600) | st.lists(st.sampled_from([b"ab", b"\x00", b"xyz"])).map(b"".join)
)
def test_lzf_reference_round_trip(data: bytes) -> None:
    block = lzf_mod.compress_reference(data)
    assert bytes(lzf_mod.decompress_reference(block, len(data))) == data
    assert bytes(lzf_mod.decompress(block, len(data))) == data
