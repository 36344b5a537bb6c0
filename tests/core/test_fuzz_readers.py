"""CI's bounded sample of ``make fuzz``: the readers' atheris harness, 20,000 inputs.

The harness runs in its own process (atheris owns the process it fuzzes); it exits non-zero
and names the input when a reader raises anything but PointCloudFormatError or reads a
malformed cloud. The corpus is a fresh one per run.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_the_readers_survive_a_bounded_fuzzing_run(tmp_path: Path) -> None:
    env = {**os.environ, "TW_FUZZ_CORPUS": str(tmp_path / "corpus")}
    out = subprocess.run(
        [sys.executable, "-m", "tests.fuzz.fuzz_readers", "-atheris_runs=20000", "-seed=7"],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr[-4000:]
    assert "fuzz_readers: 20000 inputs" in out.stderr, out.stderr[-2000:]
    assert len(list((tmp_path / "corpus").iterdir())) > len("1234567")  # it learnt inputs


def test_the_harness_refuses_what_a_reader_must_not_do(tmp_path: Path) -> None:
    """The check itself can fail: a reader error other than a refusal is not swallowed."""
    from tests.fuzz import fuzz_readers

    fuzz_readers.one_input(b"\x00" + b"VERSION 0.7\nFIELDS x y z\n")  # refused: fine
    original = fuzz_readers.read_point_cloud

    def broken(*_: object, **__: object) -> None:
        raise KeyError("a reader bug")

    fuzz_readers.read_point_cloud = broken  # type: ignore[assignment]
    try:
        with pytest.raises(KeyError):
            fuzz_readers.one_input(b"\x01junk")
    finally:
        fuzz_readers.read_point_cloud = original
