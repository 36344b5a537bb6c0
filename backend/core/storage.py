"""Content-addressed files under the data directory, written atomically.

Layout: ``<data_dir>/<category>/<sha[:2]>/<sha><suffix>`` (categories ``scans`` and
``artefacts``), temporary files in ``<data_dir>/tmp`` so the final rename stays on one file
system. A reader sees either no file or the whole file, never a torn one; the same content
stored twice is one file.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

HASH_CHUNK = 1024 * 1024


@dataclass(frozen=True)
class StoredFile:
    """A file in the store: ``path`` is relative to the data directory."""

    path: str
    sha256: str
    size_bytes: int
    created: bool
    """False when identical content was already stored."""


def sha256_of(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as f:
        while chunk := f.read(HASH_CHUNK):
            digest.update(chunk)
    return digest.hexdigest()


class Storage:
    """The file store of one deployment (shared by the API and every worker)."""

    def __init__(self, root: Path) -> None:
        self.root = root.resolve()
        self.tmp_dir = self.root / "tmp"
        self.tmp_dir.mkdir(parents=True, exist_ok=True)

    def absolute(self, relative: str) -> Path:
        path = (self.root / relative).resolve()
        if not path.is_relative_to(self.root):
            raise ValueError(f"stored path {relative!r} leaves the data directory")
        return path

    def relative_for(self, category: str, sha256: str, suffix: str) -> str:
        return f"{category}/{sha256[:2]}/{sha256}{suffix}"

    def temp_path(self, suffix: str = "") -> Path:
        """A fresh name in the store's tmp folder (the file is not created)."""
        return self.tmp_dir / f"{uuid.uuid4().hex}{suffix}"

    @contextlib.contextmanager
    def temp_file(self, suffix: str = "") -> Iterator[Path]:
        """A temporary path that is removed on exit unless it was moved into the store."""
        path = self.temp_path(suffix)
        try:
            yield path
        finally:
            path.unlink(missing_ok=True)

    def put(self, temp: Path, category: str, suffix: str, sha256: str | None = None) -> StoredFile:
        """Move a finished temp file into the store under its sha256 (fsync, then rename)."""
        sha = sha256 or sha256_of(temp)
        size = temp.stat().st_size
        relative = self.relative_for(category, sha, suffix)
        final = self.absolute(relative)
        if final.exists():
            temp.unlink(missing_ok=True)
            return StoredFile(relative, sha, size, created=False)
        final.parent.mkdir(parents=True, exist_ok=True)
        with temp.open("rb") as f:
            os.fsync(f.fileno())
        os.replace(temp, final)
        _fsync_dir(final.parent)
        return StoredFile(relative, sha, size, created=True)

    def write(self, category: str, suffix: str, writer: Callable[[Path], None]) -> StoredFile:
        """Store what ``writer(temp_path)`` writes (the writer must write exactly that path)."""
        with self.temp_file(suffix) as temp:
            writer(temp)
            if not temp.exists():
                raise RuntimeError(f"writer did not create {temp.name}")
            return self.put(temp, category, suffix)

    def remove(self, relative: str) -> None:
        self.absolute(relative).unlink(missing_ok=True)

    def files(self, category: str) -> list[str]:
        """Every stored file of a category (relative paths, sorted); for checks and tests."""
        base = self.root / category
        if not base.is_dir():
            return []
        return sorted(str(p.relative_to(self.root)) for p in base.rglob("*") if p.is_file())


def _fsync_dir(directory: Path) -> None:
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
