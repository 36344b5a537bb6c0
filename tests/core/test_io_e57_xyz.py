"""E57 and XYZ/ASCII input, held to the readers' contract: what a file holds comes back, and
every malformed file is refused with one PointCloudFormatError naming the problem (limits before
any array is made)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tubewatch.io import PointCloudFormatError, describe, read_point_cloud, write_point_cloud

RNG = np.random.default_rng(11)


# --- XYZ / ASCII ------------------------------------------------------------------------


def test_a_cloudcompare_ascii_export_reads_with_colour_and_scalars(tmp_path: Path) -> None:
    pts = RNG.uniform(-5, 5, (200, 3)) + [1000.0, 0, 0]
    rgb = RNG.integers(0, 256, (200, 3))
    dev = RNG.normal(0, 0.01, 200)
    lines = ["//X,Y,Z,R,G,B,Deviation"] + [
        f"{p[0]:.6f},{p[1]:.6f},{p[2]:.6f},{c[0]},{c[1]},{c[2]},{d:.6f}"
        for p, c, d in zip(pts, rgb, dev, strict=True)
    ]
    path = tmp_path / "export.txt"
    path.write_text("\n".join(lines) + "\n")
    cloud = read_point_cloud(path)
    np.testing.assert_allclose(cloud.points + cloud.origin, pts, atol=1e-4)
    np.testing.assert_array_equal(cloud.fields["rgb"], rgb.astype(np.uint8))
    np.testing.assert_allclose(cloud.fields["deviation"], dev, atol=1e-6)
    assert describe(path).fields == ["x", "y", "z", "r", "g", "b", "deviation"]


def test_plain_xyz_with_spaces_comments_and_blank_lines(tmp_path: Path) -> None:
    path = tmp_path / "scan.xyz"
    path.write_text("# a survey\n\n1 2 3 0.5\n4\t5\t6\t0.7\n  7 8 9 0.9  \n# end\n")
    cloud = read_point_cloud(path)
    np.testing.assert_array_equal(cloud.points, [[1, 2, 3], [4, 5, 6], [7, 8, 9]])
    np.testing.assert_allclose(cloud.fields["scalar_1"], [0.5, 0.7, 0.9])
    semis = tmp_path / "scan.csv"
    semis.write_text("x;y;z\n1;2;3\n4;5;6\n")
    assert len(read_point_cloud(semis)) == 2


@pytest.mark.parametrize(
    ("text", "problem"),
    [
        ("1 2 3\n4 5\n", "line 2: 2 columns where the first point has 3"),
        ("1 2 3\n4 five 6\n", "line 2: 'five' is not a number"),
        ("1 2\n3 4\n", "2 columns; a point needs x, y and z"),
        ("", "holds no points"),
        ("# only a comment\n", "holds no points"),
        ("a b c\n1 2 3\n", "has no x, y and z columns"),
        ("x y z i\n1 2 3\n", "the header names 4 columns, the data has 3"),
        ("x y z\n1 2 3\nwhat now\n", "line 3: 2 columns where the first point has 3"),
        ("x y z\n1 2 3\nwhat now too\n", "line 3: 'what' is not a number"),
        ("nan nan nan\n", "no point has finite coordinates"),
        ("1 2 3 " + "4 " * 3000 + "\n", "longer than 4096"),
    ],
)
def test_malformed_xyz_is_refused_naming_the_problem(
    tmp_path: Path, text: str, problem: str
) -> None:
    path = tmp_path / "bad.xyz"
    path.write_text(text)
    with pytest.raises(PointCloudFormatError, match="^XYZ file") as err:
        read_point_cloud(path)
    assert problem in str(err.value)


def test_binary_or_oversized_xyz_is_refused_before_parsing(tmp_path: Path) -> None:
    binary = tmp_path / "bin.xyz"
    binary.write_bytes(b"1 2 3\n\x00\x01\x02\xff")
    with pytest.raises(PointCloudFormatError, match="NUL bytes"):
        read_point_cloud(binary)
    latin = tmp_path / "latin.xyz"
    latin.write_bytes(b"1 2 3\n4 5 6 \xe9\n")
    with pytest.raises(PointCloudFormatError, match="not text: byte 0xe9"):
        read_point_cloud(latin)
    many = tmp_path / "many.xyz"
    many.write_text("1 2 3\n" * 50)
    with pytest.raises(PointCloudFormatError, match="exceed the limit of 10 points"):
        read_point_cloud(many, max_points=10)


def test_read_only_formats_refuse_to_be_written(tmp_path: Path) -> None:
    cloud = read_point_cloud_from([[1.0, 2.0, 3.0]], tmp_path)
    for suffix in (".xyz", ".e57"):
        with pytest.raises(PointCloudFormatError, match="is read, not written"):
            write_point_cloud(tmp_path / f"out{suffix}", cloud)


def read_point_cloud_from(points: list[list[float]], tmp: Path):  # noqa: ANN201
    path = tmp / "in.xyz"
    path.write_text("\n".join(" ".join(str(v) for v in p) for p in points) + "\n")
    return read_point_cloud(path)


# --- E57 --------------------------------------------------------------------------------


def _write_e57(path: Path, scans: list[tuple[np.ndarray, dict]]) -> None:
    import pye57

    e57 = pye57.E57(str(path), mode="w")
    try:
        for pts, extra in scans:
            data = {"cartesianX": pts[:, 0], "cartesianY": pts[:, 1], "cartesianZ": pts[:, 2]}
            data.update(extra.get("fields", {}))
            shift = extra.get("translation")
            e57.write_scan_raw(data, translation=None if shift is None else np.asarray(shift))
    finally:
        e57.close()


def test_an_e57_file_reads_every_scan_with_its_pose_intensity_and_colour(tmp_path: Path) -> None:
    a = RNG.uniform(-2, 2, (500, 3))
    b = RNG.uniform(-2, 2, (300, 3))

    def extra(n: int, shift: list[float] | None) -> dict:
        fields = {
            "intensity": RNG.uniform(0, 1, n),
            "colorRed": RNG.integers(0, 256, n).astype(np.uint8),
            "colorGreen": RNG.integers(0, 256, n).astype(np.uint8),
            "colorBlue": RNG.integers(0, 256, n).astype(np.uint8),
        }
        return {"fields": fields, "translation": shift}

    ea, eb = extra(500, None), extra(300, [10.0, 0.0, 0.5])
    path = tmp_path / "survey.e57"
    _write_e57(path, [(a, ea), (b, eb)])
    cloud = read_point_cloud(path)
    want = np.concatenate([a, b + [10.0, 0.0, 0.5]])
    np.testing.assert_allclose(cloud.points + cloud.origin, want, atol=1e-5)
    np.testing.assert_allclose(
        cloud.fields["intensity"],
        np.concatenate([ea["fields"]["intensity"], eb["fields"]["intensity"]]),
        atol=1e-6,
    )
    red = np.concatenate([ea["fields"]["colorRed"], eb["fields"]["colorRed"]])
    np.testing.assert_array_equal(cloud.fields["rgb"][:, 0], red)
    assert describe(path).to_dict()["points"] == 800


def test_malformed_e57_files_are_refused_naming_the_problem(tmp_path: Path) -> None:
    good = tmp_path / "good.e57"
    _write_e57(good, [(RNG.uniform(-1, 1, (2000, 3)), {})])
    data = good.read_bytes()
    cases = {
        "empty.e57": (b"", "shorter than an E57 header"),
        "garbage.e57": (b"PK\x03\x04" + bytes(100), "does not start with the E57 signature"),
        "signed-garbage.e57": (b"ASTM-E57" + bytes(200), "is malformed"),
        "truncated.e57": (data[: len(data) // 2], "is malformed"),
    }
    flipped = bytearray(data)
    flipped[2000] ^= 0xFF  # inside the first binary page: its checksum no longer matches
    cases["flipped.e57"] = (bytes(flipped), "")
    for name, (content, problem) in cases.items():
        path = tmp_path / name
        path.write_bytes(content)
        with pytest.raises(PointCloudFormatError) as err:
            read_point_cloud(path)
        assert str(err.value).startswith("E57 file") and problem in str(err.value), (name, err)
    with pytest.raises(PointCloudFormatError, match="exceed the limit of 100 points"):
        read_point_cloud(good, max_points=100)
