"""Fixtures shared by every test tier."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def shared_dir() -> Path:
    """The read-only shared folder beside the checkout (real data no one here wrote)."""
    return Path(os.environ.get("TUBEWATCH_SHARED_DIR", ROOT.parent / "shared"))


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """../shared/data; skips with a message where it is absent, fails in CI."""
    data = shared_dir() / "data"
    if not data.is_dir():
        message = f"real data folder {data} is absent: real-data tests need ../shared/data"
        if os.environ.get("TUBEWATCH_REQUIRE_SHARED"):
            pytest.fail(message)
        pytest.skip(message)
    return data


@pytest.fixture(scope="session")
def artifacts_dir() -> Path:
    """Where tests keep pictures and reports for people to look at (test-artifacts/)."""
    out = ROOT / "test-artifacts"
    out.mkdir(exist_ok=True)
    return out
