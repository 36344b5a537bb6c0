"""The load run, reduced for every test run: 4 concurrent 2 MB uploads and a mover streaming at
once on the embedded deployment (``make load`` runs the full one on both)."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.load.run_load import run_mode


@pytest.mark.slow
def test_uploads_and_a_mover_at_once_lose_nothing_and_double_nothing(tmp_path: Path) -> None:
    figures = run_mode("embedded", uploads=4, size_mb=2.0, movers=1, root=tmp_path)
    assert figures.errors == 0, figures.error_samples
    assert figures.scans_stored == 4 and figures.run_segments_stored == 2
    assert 0 < figures.upload_p50_s <= figures.upload_p95_s
