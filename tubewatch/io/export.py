"""A comparison as the field's tools open it: LAS 1.4 with extra bytes (PDAL, CloudCompare,
laspy) and binary PLY with scalar fields.

Both hold the reference and the aligned comparison in one cloud, in the reference's frame
(absolute coordinates: the artefact's origin plus its local points), with per point:

    deviation_m  float32  signed point-to-plane deviation (Eq. 3), NaN without support
    label        uint8    0 unchanged, 1 appeared, 2 missing, 3 displaced (``LABEL_CODES``)
    anomaly      int32    the anomaly's index in its comparison, -1 for none
    source       uint8    1 reference, 2 comparison (LAS: also its ``point_source_id``)

An intrusion (something in the vehicle envelope) is labelled appeared: it is there and was not.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any, BinaryIO, Final

import numpy as np
from numpy.typing import NDArray

from tubewatch.io._common import PointCloudFormatError, atomic_write
from tubewatch.io.viewer import ViewerArtefact

LABEL_CODES: Final = {"unchanged": 0, "appeared": 1, "missing": 2, "displaced": 3, "intrusion": 1}
SOURCE_REFERENCE: Final = 1
SOURCE_COMPARISON: Final = 2
EXPORT_FORMATS: Final = ("las", "laz", "ply")
SCALE_M: Final = 0.0001
"""LAS integer step: 0.1 mm."""


def point_labels(anomaly: NDArray[np.integer[Any]], kinds: Mapping[int, str]) -> NDArray[np.uint8]:
    """(N,) label codes of points whose anomaly index (N,) is -1 or a key of ``kinds``."""
    table = np.zeros(max(kinds, default=-1) + 2, dtype=np.uint8)  # slot 0 stands for -1
    for index, kind in kinds.items():
        if kind not in LABEL_CODES:
            raise ValueError(f"anomaly {index}: unknown kind {kind!r}")
        table[index + 1] = LABEL_CODES[kind]
    idx = np.asarray(anomaly, dtype=np.int64) + 1
    if len(idx) and (idx.min() < 0 or idx.max() >= len(table)):
        raise ValueError("a point names an anomaly the comparison does not have")
    return table[idx]


def export_columns(artefact: ViewerArtefact, kinds: Mapping[int, str]) -> dict[str, NDArray[Any]]:
    """The export's columns: xyz (N + M, 3) float64 absolute, then the per-point fields."""
    xyz = np.concatenate([artefact.reference_points, artefact.comparison_points]).astype(
        np.float64
    ) + np.asarray(artefact.origin, dtype=np.float64)
    anomaly = np.concatenate([artefact.reference_labels, artefact.comparison_labels])
    source = np.concatenate(
        [
            np.full(len(artefact.reference_points), SOURCE_REFERENCE, dtype=np.uint8),
            np.full(len(artefact.comparison_points), SOURCE_COMPARISON, dtype=np.uint8),
        ]
    )
    deviation = np.concatenate(
        [artefact.reference_deviation_m, artefact.comparison_deviation_m]
    ).astype(np.float32)
    return {
        "xyz": xyz,
        "deviation_m": deviation,
        "label": point_labels(anomaly, kinds),
        "anomaly": anomaly.astype(np.int32),
        "source": source,
    }


def write_comparison_las(
    path: str | os.PathLike[str],
    artefact: ViewerArtefact,
    kinds: Mapping[int, str],
    *,
    compressed: bool = False,
) -> None:
    """LAS 1.4, point format 6, 0.1 mm steps about the artefact's origin, extra bytes
    ``deviation_m``, ``label``, ``anomaly``, ``source`` (LAZ when ``compressed``)."""
    import laspy

    cols = export_columns(artefact, kinds)
    origin = np.asarray(artefact.origin, dtype=np.float64)
    ints = np.round((cols["xyz"] - origin) / SCALE_M)
    if len(ints) and np.abs(ints).max() > np.iinfo(np.int32).max:
        raise PointCloudFormatError("LAS export: points too far from the origin for 0.1 mm steps")
    header = laspy.LasHeader(point_format=6, version="1.4")
    header.scales = np.full(3, SCALE_M)
    header.offsets = origin
    header.add_extra_dims(
        [
            laspy.ExtraBytesParams(
                name="deviation_m", type=np.float32, description="signed deviation, m"
            ),
            laspy.ExtraBytesParams(
                name="label", type=np.uint8, description="0 unch 1 appear 2 miss 3 displ"
            ),
            laspy.ExtraBytesParams(name="anomaly", type=np.int32, description="anomaly, -1 none"),
            laspy.ExtraBytesParams(name="source", type=np.uint8, description="1 ref 2 cmp"),
        ]
    )
    las = laspy.LasData(header)
    las.X = ints[:, 0].astype(np.int32)
    las.Y = ints[:, 1].astype(np.int32)
    las.Z = ints[:, 2].astype(np.int32)
    las.point_source_id = cols["source"].astype(np.uint16)
    for name in ("deviation_m", "label", "anomaly", "source"):
        las[name] = cols[name]

    def write(f: BinaryIO) -> None:
        las.write(f, do_compress=compressed)

    atomic_write(Path(path), write)


def write_comparison_ply(
    path: str | os.PathLike[str], artefact: ViewerArtefact, kinds: Mapping[int, str]
) -> None:
    """Binary little-endian PLY: double x, y, z and the scalar fields as properties."""
    cols = export_columns(artefact, kinds)
    n = len(cols["xyz"])
    record = np.dtype(
        [
            ("x", "<f8"),
            ("y", "<f8"),
            ("z", "<f8"),
            ("deviation_m", "<f4"),
            ("label", "u1"),
            ("anomaly", "<i4"),
            ("source", "u1"),
        ]
    )
    table = np.empty(n, dtype=record)
    table["x"], table["y"], table["z"] = cols["xyz"][:, 0], cols["xyz"][:, 1], cols["xyz"][:, 2]
    for name in ("deviation_m", "label", "anomaly", "source"):
        table[name] = cols[name]
    header = "\n".join(
        [
            "ply",
            "format binary_little_endian 1.0",
            "comment TubeWatch comparison: label 0 unchanged 1 appeared 2 missing 3 displaced",
            "comment source 1 reference 2 comparison; deviation_m NaN without support",
            f"element vertex {n}",
            "property double x",
            "property double y",
            "property double z",
            "property float deviation_m",
            "property uchar label",
            "property int anomaly",
            "property uchar source",
            "end_header",
            "",
        ]
    ).encode("ascii")

    def write(f: BinaryIO) -> None:
        f.write(header)
        f.write(table.tobytes())

    atomic_write(Path(path), write)


def write_comparison(
    path: str | os.PathLike[str], artefact: ViewerArtefact, kinds: Mapping[int, str]
) -> None:
    """Write the export in the format of ``path``'s suffix (.las, .laz or .ply)."""
    suffix = Path(path).suffix.lower().lstrip(".")
    if suffix not in EXPORT_FORMATS:
        raise PointCloudFormatError(
            f"cannot export a comparison as {Path(path).name!r}: its suffix must be one of "
            f".{', .'.join(EXPORT_FORMATS)}"
        )
    if suffix == "ply":
        write_comparison_ply(path, artefact, kinds)
    else:
        write_comparison_las(path, artefact, kinds, compressed=suffix == "laz")
