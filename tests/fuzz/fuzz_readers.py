"""Coverage-guided fuzzing of the core's readers (atheris): every input reads or is refused.

Each input is one byte choosing the format, then the file's bytes. The file is written to a
RAM-backed folder and read with ``read_point_cloud``; a read must give a well-formed cloud and
a refusal must be :class:`PointCloudFormatError` with a message. Anything else (another
exception, a hang, a crash) is a finding, and atheris keeps the input that caused it.

    python -m tests.fuzz.fuzz_readers -atheris_runs=1000000   # make fuzz
    python -m tests.fuzz.fuzz_readers -atheris_runs=5000 -seed=1

The corpus starts from small valid files of every format (``seed_corpus``).
"""

from __future__ import annotations

import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import atheris
import numpy as np

with atheris.instrument_imports(include=["tubewatch.io"]):
    # Each reader module by name: the readers import them lazily, after this block.
    import tubewatch.io._common
    import tubewatch.io.las
    import tubewatch.io.lzf
    import tubewatch.io.npz
    import tubewatch.io.pcd
    import tubewatch.io.ply  # noqa: F401
    from tubewatch.io import PointCloudFormatError, read_point_cloud, write_point_cloud

from tubewatch.scan.types import PointCloud  # noqa: E402

FORMATS = (
    ("pcd", "ascii"),
    ("pcd", "binary"),
    ("pcd", "binary_compressed"),
    ("ply", None),
    ("npz", None),
    ("las", None),
    ("laz", None),
)
MAX_POINTS = 100_000
WORK = Path(
    tempfile.mkdtemp(prefix="tw-fuzz-", dir="/dev/shm" if os.path.isdir("/dev/shm") else None)
)


def _cloud() -> PointCloud:
    rng = np.random.default_rng(0)
    n = 12
    fields: dict[str, Any] = {
        "intensity": rng.integers(0, 4000, n).astype(np.uint16),
        "rgb": rng.integers(0, 256, (n, 3), dtype=np.uint8),
    }
    return PointCloud(rng.normal(size=(n, 3)).astype(np.float32), fields, width=4, height=3)


def seed_corpus(folder: Path) -> None:
    """One small valid file of each format, prefixed with its format byte."""
    folder.mkdir(parents=True, exist_ok=True)
    cloud = _cloud()
    for index, (fmt, data) in enumerate(FORMATS):
        path = WORK / f"seed.{fmt}"
        write_point_cloud(path, cloud, format=fmt, pcd_data=data or "binary")
        (folder / f"seed-{index}-{fmt}-{data or 'x'}").write_bytes(
            bytes([index]) + path.read_bytes()
        )
        path.unlink()


def one_input(data: bytes) -> None:
    """The check of one input (also called directly by the bounded test)."""
    if not data:
        return
    fmt = FORMATS[data[0] % len(FORMATS)][0]
    path = WORK / f"input.{fmt}"
    path.write_bytes(data[1:])
    try:
        cloud = read_point_cloud(path, max_points=MAX_POINTS)
    except PointCloudFormatError as err:
        if not str(err):
            raise AssertionError("a refusal must say what is wrong") from err
        return
    if cloud.points.ndim != 2 or cloud.points.shape[1] != 3 or cloud.points.dtype != np.float32:
        raise AssertionError(f"points of shape {cloud.points.shape}, {cloud.points.dtype}")
    if len(cloud) > MAX_POINTS:
        raise AssertionError(f"{len(cloud)} points read past max_points={MAX_POINTS}")
    for name, values in cloud.fields.items():
        if len(values) != len(cloud):
            raise AssertionError(f"field {name} has {len(values)} values for {len(cloud)} points")


def main(argv: list[str]) -> None:
    corpus = Path(os.environ.get("TW_FUZZ_CORPUS", Path(__file__).parent / "corpus"))
    seed_corpus(corpus)
    started = time.monotonic()
    runs = [0]

    def counted(data: bytes) -> None:
        runs[0] += 1
        one_input(data)

    import atexit

    def report() -> None:
        took = time.monotonic() - started
        print(f"fuzz_readers: {runs[0]} inputs in {took:.0f} s", file=sys.stderr, flush=True)

    atexit.register(report)
    atheris.Setup([argv[0], *argv[1:], "-max_len=8192", str(corpus)], counted)
    atheris.Fuzz()


if __name__ == "__main__":
    main(sys.argv)
