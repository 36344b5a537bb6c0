"""tubewatch.io on real files no one here wrote, and round trips through every format.

Coordinates are checked against Open3D's tensor reader, a second implementation of PCD and PLY.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from numpy.typing import NDArray

from tubewatch.io import (
    DEFAULT_MAX_POINTS,
    CloudInfo,
    PointCloudFormatError,
    describe,
    read_point_cloud,
    write_point_cloud,
)
from tubewatch.io import lzf as lzf_mod
from tubewatch.io._common import atomic_write
from tubewatch.scan.types import PointCloud

o3d = pytest.importorskip("open3d")

# file -> (points, finite points, fields as in the file), from ../shared/data/README.md
REAL_PCD = {
    "bun0.pcd": (397, 397, ["x", "y", "z", "normal_x", "normal_y", "normal_z", "curvature"]),
    "bunny.pcd": (397, 397, ["x", "y", "z"]),
    "colored_cloud.pcd": (
        1000,
        1000,
        ["x", "y", "z", "rgb", "normal_x", "normal_y", "normal_z", "curvature"],
    ),
    "car6.pcd": (10031, 10031, ["x", "y", "z"]),
    "milk.pcd": (13704, 13704, ["x", "y", "z"]),
    "cturtle.pcd": (167198, 167198, ["x", "y", "z", "intensity"]),
    "office1.pcd": (307200, 254456, ["x", "y", "z", "rgb"]),
}
BUNNY_BBOX = ((-0.094, 0.037, -0.055), (0.060, 0.184, 0.058))


def o3d_read(path: Path) -> Any:
    cloud = o3d.t.io.read_point_cloud(str(path))
    assert len(cloud.point.positions) > 0, f"Open3D read nothing from {path}"
    return cloud


# ---------------------------------------------------------------------------------------------
# Real files


@pytest.mark.parametrize("name", sorted(REAL_PCD))
def test_real_pcd_counts_fields_and_open3d_coordinates(shared_data: Path, name: str) -> None:
    path = shared_data / "real-pcd" / name
    points, finite, fields = REAL_PCD[name]
    cloud = read_point_cloud(path)
    info = describe(path)
    assert (len(cloud), int(cloud.finite_mask.sum())) == (points, finite)
    assert (info.points, info.finite_points, info.fields, info.format) == (
        points,
        finite,
        fields,
        "pcd",
    )
    assert cloud.points.dtype == np.float32 and cloud.points.shape == (points, 3)
    ref = o3d_read(path)
    # Same coordinates bit for bit (NaN where Open3D has NaN), all files here are float32.
    np.testing.assert_array_equal(cloud.absolute(), ref.point.positions.numpy().astype(np.float64))
    if "normals" in ref.point:
        ours = np.stack([cloud.fields[f"normal_{a}"] for a in "xyz"], axis=1)
        np.testing.assert_array_equal(ours, ref.point.normals.numpy())
    if "colors" in ref.point:
        np.testing.assert_array_equal(cloud.fields["rgb"], ref.point.colors.numpy())


@pytest.mark.parametrize("name", ["bun0.pcd", "bunny.pcd"])
def test_bunny_bounds(shared_data: Path, name: str) -> None:
    info = describe(shared_data / "real-pcd" / name)
    assert info.bbox_min is not None and info.bbox_max is not None
    np.testing.assert_allclose(info.bbox_min, BUNNY_BBOX[0], atol=6e-4)
    np.testing.assert_allclose(info.bbox_max, BUNNY_BBOX[1], atol=6e-4)


def test_cturtle_keeps_intensity(shared_data: Path) -> None:
    path = shared_data / "real-pcd" / "cturtle.pcd"
    cloud = read_point_cloud(path)
    intensity = cloud.fields["intensity"]
    assert intensity.shape == (167198,) and intensity.dtype == np.float32
    assert np.ptp(intensity) > 0
    np.testing.assert_array_equal(intensity, o3d_read(path).point.intensity.numpy()[:, 0])


def test_office1_is_organised_with_nan(shared_data: Path) -> None:
    cloud = read_point_cloud(shared_data / "real-pcd" / "office1.pcd")
    assert (cloud.width, cloud.height) == (640, 480)
    assert int(cloud.finite_mask.sum()) == 254456
    assert np.isnan(cloud.points).any(axis=1).sum() == 307200 - 254456
    rgb = cloud.fields["rgb"]
    assert rgb.shape == (307200, 3) and rgb.dtype == np.uint8
    assert len(np.unique(rgb[cloud.finite_mask], axis=0)) > 100


def test_colored_cloud_rgb_decoded(shared_data: Path) -> None:
    cloud = read_point_cloud(shared_data / "real-pcd" / "colored_cloud.pcd")
    rgb = cloud.fields["rgb"]
    assert rgb.shape == (1000, 3) and rgb.dtype == np.uint8
    assert (cloud.width, cloud.height) == (1, 1000)
    assert rgb.std(axis=0).min() > 0  # three real channels, not a constant or a bit pattern


@pytest.mark.parametrize(("name", "count"), [("source.ply", 69792), ("target.ply", 69088)])
def test_real_registration_ply(shared_data: Path, name: str, count: int) -> None:
    path = shared_data / "real-registration" / name
    cloud = read_point_cloud(path)
    assert len(cloud) == count
    assert list(cloud.fields) == ["intensity"]  # CloudCompare's scalar_intensity
    assert describe(path).fields == ["x", "y", "z", "scalar_intensity"]
    ref = o3d_read(path)
    np.testing.assert_array_equal(cloud.points, ref.point.positions.numpy())
    np.testing.assert_array_equal(
        cloud.fields["intensity"], ref.point.scalar_intensity.numpy()[:, 0]
    )
    if name == "source.ply":  # README: "about 42 x 58 x 12 m" (target reaches further in y)
        extent = cloud.points.max(axis=0) - cloud.points.min(axis=0)
        np.testing.assert_allclose(extent, [42, 58, 12], atol=1.5)


def test_real_files_survive_every_writer(shared_data: Path, tmp_path: Path) -> None:
    """office1 (organised, NaN, rgb) written by us as PCD of each kind reads back identically."""
    cloud = read_point_cloud(shared_data / "real-pcd" / "office1.pcd")
    for kind in ("binary", "binary_compressed", "ascii"):
        out = tmp_path / f"office1-{kind}.pcd"
        write_point_cloud(out, cloud, pcd_data=kind)
        assert_same_cloud(read_point_cloud(out), cloud)
        ref = o3d_read(out)
        np.testing.assert_array_equal(ref.point.positions.numpy(), cloud.points)
        np.testing.assert_array_equal(ref.point.colors.numpy(), cloud.fields["rgb"])


# ---------------------------------------------------------------------------------------------
# Round trips


def assert_same_cloud(got: PointCloud, want: PointCloud, *, exact_dtypes: bool = True) -> None:
    np.testing.assert_array_equal(got.points, want.points)
    np.testing.assert_array_equal(got.origin, want.origin)
    assert (got.width, got.height) == (want.width, want.height)
    assert list(got.fields) == list(want.fields)
    for name, values in want.fields.items():
        np.testing.assert_array_equal(got.fields[name], values, err_msg=name)
        if exact_dtypes:
            assert got.fields[name].dtype == values.dtype, name


def synthetic_cloud(n: int = 200, seed: int = 0, *, wide_ints: bool = True) -> PointCloud:
    """A cloud with every kind of field a file can carry, in a 20 m tube-sized box."""
    rng = np.random.default_rng(seed)
    points = (rng.random((n, 3)) * [20.0, 3.0, 3.0] - [0, 1.5, 1.5]).astype(np.float32)
    fields: dict[str, NDArray[Any]] = {
        "intensity": rng.random(n).astype(np.float32) * 100,
        "rgb": rng.integers(0, 256, (n, 3), dtype=np.uint8),
        "normal": rng.normal(size=(n, 3)).astype(np.float32),
        "timestamp": rng.random(n) * 1e9,
        "ring": rng.integers(0, 16, n).astype(np.uint16),
        "label": rng.integers(-1000, 1000, n).astype(np.int32),
        "flag": rng.integers(-128, 128, n).astype(np.int8),
        "count8": rng.integers(0, 256, n).astype(np.uint8),
    }
    if wide_ints:
        fields["id"] = rng.integers(0, 2**63, n, dtype=np.int64)
        fields["mask"] = rng.integers(0, 2**64 - 1, n, dtype=np.uint64)
    return PointCloud(points, fields)


@pytest.mark.parametrize("kind", ["binary", "binary_compressed", "ascii"])
def test_pcd_round_trip_and_open3d(tmp_path: Path, kind: str) -> None:
    cloud = synthetic_cloud()
    path = tmp_path / "c.pcd"
    write_point_cloud(path, cloud, pcd_data=kind)
    assert path.read_bytes().count(f"DATA {kind}\n".encode()) == 1
    assert_same_cloud(read_point_cloud(path), cloud)
    ref = o3d_read(path)
    np.testing.assert_array_equal(ref.point.positions.numpy(), cloud.points)
    np.testing.assert_array_equal(ref.point.intensity.numpy()[:, 0], cloud.fields["intensity"])
    np.testing.assert_array_equal(ref.point.colors.numpy(), cloud.fields["rgb"])


@pytest.mark.parametrize("kind", ["binary", "binary_compressed", "ascii"])
def test_pcd_round_trip_organised_with_nan_and_alpha(tmp_path: Path, kind: str) -> None:
    rng = np.random.default_rng(1)
    points = rng.normal(size=(12, 3)).astype(np.float32)
    points[[1, 5, 7]] = np.nan
    fields: dict[str, NDArray[Any]] = {
        "rgb": rng.integers(0, 256, (12, 3), dtype=np.uint8),
        "alpha": rng.integers(0, 256, 12, dtype=np.uint8),
        "curvature": np.where(np.arange(12) % 2 == 0, np.nan, 1.5).astype(np.float32),
    }
    cloud = PointCloud(points, fields, width=4, height=3)
    path = tmp_path / "o.pcd"
    write_point_cloud(path, cloud, pcd_data=kind)
    assert b"FIELDS x y z rgba curvature" in path.read_bytes()
    assert_same_cloud(read_point_cloud(path), cloud)
    assert describe(path).fields == ["x", "y", "z", "rgba", "curvature"]


@pytest.mark.parametrize("fmt", ["pcd", "ply", "npz"])
def test_far_origin_round_trip_keeps_the_split(tmp_path: Path, fmt: str) -> None:
    """A segment 12 km down the tube: float64 in the file, the same local points back."""
    base = synthetic_cloud(50, wide_ints=False)
    origin = np.array([12_345.678, -250.5, 3.25])
    cloud = PointCloud(base.points, {"intensity": base.fields["intensity"]}, origin)
    path = tmp_path / f"far.{fmt}"
    write_point_cloud(path, cloud)
    got = read_point_cloud(path)
    np.testing.assert_array_equal(got.origin, origin)
    np.testing.assert_allclose(got.points, cloud.points, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(got.fields["intensity"], cloud.fields["intensity"])
    if fmt != "npz":
        ref = o3d_read(path)  # Open3D reads the absolute float64 coordinates
        np.testing.assert_allclose(ref.point.positions.numpy(), cloud.absolute(), rtol=0, atol=1e-9)


def test_far_coordinates_get_a_local_origin(tmp_path: Path) -> None:
    """Absolute float64 coordinates 10 km out, written by someone else: millimetres kept."""
    rng = np.random.default_rng(2)
    absolute = rng.random((100, 3)) * [30, 3, 3] + [10_000.0, 500.0, 2.0]
    lines = [
        "VERSION 0.7",
        "FIELDS x y z",
        "SIZE 8 8 8",
        "TYPE F F F",
        "COUNT 1 1 1",
        "WIDTH 100",
        "HEIGHT 1",
        "POINTS 100",
        "DATA binary",
    ]
    path = tmp_path / "utm.pcd"
    path.write_bytes(("\n".join(lines) + "\n").encode() + absolute.astype("<f8").tobytes())
    cloud = read_point_cloud(path)
    assert np.abs(cloud.points).max() < 20
    np.testing.assert_array_equal(cloud.origin, np.round(cloud.origin))  # whole metres
    np.testing.assert_allclose(cloud.absolute(), absolute, rtol=0, atol=2e-6)


def test_ply_round_trip_and_open3d(tmp_path: Path) -> None:
    cloud = synthetic_cloud(wide_ints=False)
    path = tmp_path / "c.ply"
    write_point_cloud(path, cloud)
    got = read_point_cloud(path)
    # (N, K) fields other than rgb come back as one field per column.
    flat = dict(cloud.fields)
    normal = flat.pop("normal")
    expected_fields = {**flat, **{f"normal_{j}": normal[:, j] for j in range(3)}}
    assert set(got.fields) == set(expected_fields)
    for name, values in expected_fields.items():
        np.testing.assert_array_equal(got.fields[name], values, err_msg=name)
        assert got.fields[name].dtype == values.dtype
    np.testing.assert_array_equal(got.points, cloud.points)
    ref = o3d_read(path)
    np.testing.assert_array_equal(ref.point.positions.numpy(), cloud.points)
    np.testing.assert_array_equal(ref.point.intensity.numpy()[:, 0], cloud.fields["intensity"])
    np.testing.assert_array_equal(ref.point.colors.numpy(), cloud.fields["rgb"])


def test_ply_narrows_64_bit_integers_that_fit(tmp_path: Path) -> None:
    cloud = PointCloud(np.zeros((3, 3), np.float32), {"id": np.array([1, 2, 3], np.int64)})
    write_point_cloud(tmp_path / "i.ply", cloud)
    got = read_point_cloud(tmp_path / "i.ply")
    assert got.fields["id"].dtype == np.int32
    np.testing.assert_array_equal(got.fields["id"], [1, 2, 3])


def test_ply_reads_open3d_output_and_ascii(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    pts = rng.normal(size=(30, 3)).astype(np.float32)
    t = o3d.t.geometry.PointCloud(o3d.core.Tensor(pts))
    t.point.colors = o3d.core.Tensor(rng.integers(0, 256, (30, 3), dtype=np.uint8))
    t.point.intensity = o3d.core.Tensor(rng.random((30, 1)).astype(np.float32))
    for ascii_ in (False, True):
        path = tmp_path / f"o3d-{ascii_}.ply"
        o3d.t.io.write_point_cloud(str(path), t, write_ascii=ascii_)
        got = read_point_cloud(path)
        tol = 1e-5 if ascii_ else 0.0  # Open3D writes six significant digits in ascii
        np.testing.assert_allclose(got.points, pts, rtol=tol, atol=tol)
        np.testing.assert_array_equal(got.fields["rgb"], t.point.colors.numpy())
        np.testing.assert_allclose(
            got.fields["intensity"], t.point.intensity.numpy()[:, 0], rtol=tol, atol=tol
        )


@pytest.mark.parametrize("fmt", ["las", "laz"])
def test_las_round_trip(tmp_path: Path, fmt: str) -> None:
    rng = np.random.default_rng(4)
    n = 300
    fields: dict[str, NDArray[Any]] = {
        "intensity": rng.integers(0, 65536, n).astype(np.uint16),
        "rgb": rng.integers(0, 256, (n, 3), dtype=np.uint8),
        "curvature": rng.random(n).astype(np.float32),
        "normal": rng.normal(size=(n, 3)).astype(np.float32),
        "ring": rng.integers(0, 16, n).astype(np.uint16),
    }
    origin = np.array([651_000.0, 5_400_000.0, 120.0])  # UTM-like
    points = (rng.random((n, 3)) * [40, 3, 3]).astype(np.float32)
    cloud = PointCloud(points, fields, origin)
    path = tmp_path / f"c.{fmt}"
    write_point_cloud(path, cloud)
    got = read_point_cloud(path)
    np.testing.assert_array_equal(got.origin, origin)  # from the header offsets
    # 0.1 mm scale: within half a step, plus float32 rounding of the local value.
    np.testing.assert_allclose(got.points, points, rtol=0, atol=0.5e-4 + 1e-5)
    assert list(got.fields) == ["intensity", "rgb", "curvature", "normal", "ring"]
    for name, values in fields.items():
        np.testing.assert_array_equal(got.fields[name], values, err_msg=name)
        assert got.fields[name].dtype == values.dtype, name
    assert describe(path).format == fmt


def test_las_integral_float_intensity_is_stored(tmp_path: Path) -> None:
    cloud = PointCloud(
        np.zeros((3, 3), np.float32), {"intensity": np.array([0.0, 7.0, 65535.0], np.float32)}
    )
    write_point_cloud(tmp_path / "i.las", cloud)
    np.testing.assert_array_equal(
        read_point_cloud(tmp_path / "i.las").fields["intensity"], [0, 7, 65535]
    )


def test_npz_round_trip_everything(tmp_path: Path) -> None:
    base = synthetic_cloud()
    points = base.points.copy()
    points[::7] = np.nan
    cloud = PointCloud(points, base.fields, np.array([1.0, 2.0, 3.0]), width=20, height=10)
    write_point_cloud(tmp_path / "c.npz", cloud)
    assert_same_cloud(read_point_cloud(tmp_path / "c.npz"), cloud)


def test_format_argument_overrides_suffix(tmp_path: Path) -> None:
    cloud = synthetic_cloud(20, wide_ints=False)
    path = tmp_path / "scan.bin"
    write_point_cloud(path, cloud, format="ply")
    assert path.read_bytes().startswith(b"ply\n")
    np.testing.assert_array_equal(read_point_cloud(path, format="ply").points, cloud.points)
    with pytest.raises(PointCloudFormatError, match="suffix"):
        read_point_cloud(path)
    with pytest.raises(PointCloudFormatError, match="unknown point-cloud format 'obj'"):
        read_point_cloud(path, format="obj")


def test_empty_cloud_round_trips(tmp_path: Path) -> None:
    empty = PointCloud(np.zeros((0, 3), np.float32), {"intensity": np.zeros(0, np.float32)})
    for name in ("a.pcd", "b.ply", "c.npz"):
        write_point_cloud(tmp_path / name, empty)
        assert len(read_point_cloud(tmp_path / name)) == 0
    for kind in ("ascii", "binary_compressed"):
        write_point_cloud(tmp_path / f"{kind}.pcd", empty, pcd_data=kind)
        assert len(read_point_cloud(tmp_path / f"{kind}.pcd")) == 0
    assert describe(tmp_path / "a.pcd").bbox_min is None


# ---------------------------------------------------------------------------------------------
# Writing refuses what a format cannot hold, and never damages what is stored


def test_write_refusals_leave_the_existing_file(tmp_path: Path) -> None:
    good = synthetic_cloud(10, wide_ints=False)
    cases: list[tuple[str, PointCloud, str]] = [
        (
            "x.las",
            PointCloud(np.zeros((2, 3), np.float32), {"intensity": np.array([0.5, 1], np.float32)}),
            "intensity.*integers 0..65535",
        ),
        (
            "x.las",
            PointCloud(np.array([[0, 0, 0], [np.nan, 0, 0]], np.float32)),
            "non-finite coordinates",
        ),
        ("x.las", PointCloud(np.array([[300_000, 0, 0]], np.float32)), "32-bit"),
        (
            "x.pcd",
            PointCloud(np.zeros((2, 3), np.float32), {"rgb": np.zeros((2, 3), np.float32)}),
            "'rgb' must be .N, 3. uint8",
        ),
        (
            "x.pcd",
            PointCloud(np.zeros((2, 3), np.float32), {"bad name": np.zeros(2)}),
            "field name 'bad name'",
        ),
        ("x.ply", PointCloud(np.zeros((2, 3), np.float32), {"z": np.zeros(2)}), "clashes"),
        (
            "x.ply",
            PointCloud(np.zeros((1, 3), np.float32), {"id": np.array([2**40], np.int64)}),
            "64-bit",
        ),
        (
            "x.npz",
            PointCloud(np.zeros((1, 3), np.float32), {"s": np.array(["a"])}),
            "not numeric",
        ),
    ]
    for name, bad, message in cases:
        path = tmp_path / name
        write_point_cloud(path, good if not name.endswith(".las") else PointCloud(good.points))
        before = path.read_bytes()
        with pytest.raises(PointCloudFormatError, match=message):
            write_point_cloud(path, bad)
        assert path.read_bytes() == before, name
    with pytest.raises(ValueError, match="pcd_data"):
        write_point_cloud(tmp_path / "x.pcd", good, pcd_data="zip")
    with pytest.raises(TypeError, match="PointCloud"):
        write_point_cloud(tmp_path / "x.pcd", np.zeros((3, 3)))  # type: ignore[arg-type]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.las", "x.npz", "x.pcd", "x.ply"]


def test_a_failing_write_keeps_the_old_file_and_no_temporary(tmp_path: Path) -> None:
    path = tmp_path / "keep.pcd"
    path.write_bytes(b"precious")

    def explode(f: Any) -> None:
        f.write(b"half")
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        atomic_write(path, explode)
    assert path.read_bytes() == b"precious"
    assert [p.name for p in tmp_path.iterdir()] == ["keep.pcd"]


# ---------------------------------------------------------------------------------------------
# describe


def test_describe_file_and_cloud(shared_data: Path) -> None:
    path = shared_data / "real-pcd" / "office1.pcd"
    info = describe(path)
    assert isinstance(info, CloudInfo)
    d = info.to_dict()
    assert set(d) == {"points", "finite_points", "fields", "bbox_min", "bbox_max"}
    assert json.loads(json.dumps(d)) == d
    assert d["points"] == 307200 and d["finite_points"] == 254456
    cloud = read_point_cloud(path)
    finite = cloud.points[cloud.finite_mask]
    np.testing.assert_allclose(d["bbox_min"], finite.min(axis=0))
    np.testing.assert_allclose(d["bbox_max"], finite.max(axis=0))
    text = str(info)
    assert "307200" in text and "254456" in text and "x y z rgb" in text and "pcd" in text
    mem = describe(cloud)
    assert mem.format is None and mem.fields == ["x", "y", "z", "rgb"]
    assert mem.to_dict() == d


def test_describe_uses_absolute_coordinates() -> None:
    cloud = PointCloud(np.array([[0, 0, 0], [1, 2, 3]], np.float32), origin=np.array([100.0, 0, 0]))
    info = describe(cloud)
    assert info.bbox_min == (100.0, 0.0, 0.0) and info.bbox_max == (101.0, 2.0, 3.0)


def test_default_limit_is_configurable(tmp_path: Path) -> None:
    assert DEFAULT_MAX_POINTS >= 10_000_000
    cloud = synthetic_cloud(100, wide_ints=False)
    for name in ("a.pcd", "b.ply", "c.npz", "d.las"):
        path = tmp_path / name
        write_point_cloud(path, cloud if name != "d.las" else PointCloud(cloud.points))
        assert len(read_point_cloud(path, max_points=100)) == 100
        with pytest.raises(PointCloudFormatError, match="max_points"):
            read_point_cloud(path, max_points=99)


# ---------------------------------------------------------------------------------------------
# LZF: our reference implementation against the python-lzf fast path


def lzf_samples() -> list[bytes]:
    rng = np.random.default_rng(5)
    floats = rng.normal(size=3000).astype(np.float32)
    return [
        b"",
        b"a",
        b"abcabcabcabcabc",
        bytes(5000),
        rng.integers(0, 256, 4000, dtype=np.uint8).tobytes(),
        rng.integers(0, 3, 9000, dtype=np.uint8).tobytes(),
        floats.tobytes(),
        np.sort(floats).tobytes(),
        (b"tube segment " * 400) + bytes(range(256)) * 40,
    ]


@pytest.mark.parametrize("index", range(len(lzf_samples())))
def test_lzf_reference_and_fast_path_agree(index: int) -> None:
    lzf_c = pytest.importorskip("lzf")
    data = lzf_samples()[index]
    ours = lzf_mod.compress_reference(data)
    assert bytes(lzf_mod.decompress_reference(ours, len(data))) == data
    if data:
        assert lzf_c.decompress(ours, len(data)) == data  # the C decoder reads our blocks
        theirs = lzf_mod.compress(data)
        assert bytes(lzf_mod.decompress_reference(theirs, len(data))) == data
        assert bytes(lzf_mod.decompress(theirs, len(data))) == data
    if len(data) > 1000:
        # It compresses about as well as liblzf (and a run of zeros very well).
        assert len(ours) <= 1.1 * len(lzf_c.compress(data, 2 * len(data)))
        if len(set(data)) == 1:
            assert len(ours) < len(data) / 50


def test_lzf_reference_decodes_real_pcl_blocks(shared_data: Path) -> None:
    """car6.pcd was compressed by PCL's liblzf: our decoder gives what python-lzf gives."""
    import struct

    lzf_c = pytest.importorskip("lzf")
    raw = (shared_data / "real-pcd" / "car6.pcd").read_bytes()
    start = raw.index(b"DATA binary_compressed\n") + len(b"DATA binary_compressed\n")
    compressed, size = struct.unpack_from("<II", raw, start)
    block = raw[start + 8 : start + 8 + compressed]
    assert bytes(lzf_mod.decompress_reference(block, size)) == lzf_c.decompress(block, size)
