"""Settings refuse example secrets outside development; the store writes atomically."""

from __future__ import annotations

import threading
from pathlib import Path

import pytest

from backend.core.settings import Settings
from backend.core.storage import LocalStorage, sha256_of


def test_example_passwords_are_refused_outside_development() -> None:
    url = "postgresql+psycopg://tubewatch:changethis@db:5432/tubewatch"
    assert Settings(database_url=url).database_url == url  # development: fine
    with pytest.raises(ValueError, match="example password 'changethis'"):
        Settings(environment="production", database_url=url)
    with pytest.raises(ValueError, match="redis_url"):
        Settings(environment="staging", redis_url="redis://:changethis@redis:6379/0")
    ok = Settings(environment="production", database_url=url.replace("changethis", "s3cr3t-x9"))
    assert ok.sqlalchemy_url.endswith("/tubewatch")


def test_embedded_and_distributed_urls(tmp_path: Path) -> None:
    embedded = Settings(data_dir=tmp_path, database_url=None, redis_url=None)
    assert embedded.embedded and embedded.sqlalchemy_url == f"sqlite:///{tmp_path}/tubewatch.sqlite"
    assert embedded.celery_broker_url == f"sqla+sqlite:///{tmp_path}/broker.sqlite"
    assert not embedded.uses_redis
    dist = Settings(database_url="postgresql://u@h/db", redis_url="redis://h:6379/3")
    assert dist.sqlalchemy_url == "postgresql+psycopg://u@h/db" and dist.uses_redis
    assert dist.redis_visibility_timeout_s > dist.task_time_limit_s


def test_store_is_content_addressed_and_never_shows_a_partial_file(tmp_path: Path) -> None:
    store = LocalStorage(tmp_path)
    payload = b"x" * (3 << 20)

    def write(path: Path) -> None:
        path.write_bytes(payload)

    seen: list[int] = []
    stop = threading.Event()
    target = tmp_path / store.relative_for("artefacts", sha256_of_bytes(payload), ".bin")

    def watch() -> None:  # a reader polling the final name sees nothing or everything
        while not stop.is_set():
            if target.exists():
                seen.append(len(target.read_bytes()))

    reader = threading.Thread(target=watch)
    reader.start()
    first = store.write("artefacts", ".bin", write)
    stop.set()
    reader.join()
    assert first.created and store.absolute(first.path).read_bytes() == payload
    assert set(seen) <= {len(payload)}
    again = store.write("artefacts", ".bin", write)
    assert not again.created and again.path == first.path
    assert list(store.tmp_dir.iterdir()) == []
    assert sha256_of(store.absolute(first.path)) == first.sha256
    with pytest.raises(ValueError, match="leaves the store"):
        store.absolute("../../etc/passwd")


def sha256_of_bytes(data: bytes) -> str:
    import hashlib

    return hashlib.sha256(data).hexdigest()
