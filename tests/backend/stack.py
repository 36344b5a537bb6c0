"""Real service stacks for the tests: embedded (SQLite + local broker) and distributed
(a fresh PostgreSQL database and an isolated Redis key space), plus real worker processes.

Nothing here is a fake: the API runs in-process through Starlette's TestClient or as a real
``tubewatch serve``, the worker is a real ``celery worker`` process.
"""

from __future__ import annotations

import contextlib
import io
import os
import socket
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
import sqlalchemy as sa
from sqlalchemy.engine import make_url

from backend.core.db import make_engine, make_sessionmaker, migrate
from backend.core.settings import Settings
from backend.core.storage import Storage, open_storage
from tubewatch.io import write_point_cloud
from tubewatch.scan.types import PointCloud

ROOT = Path(__file__).resolve().parents[2]
MODES = (
    pytest.param("embedded", id="embedded"),
    pytest.param("postgres", id="postgres", marks=[pytest.mark.postgres, pytest.mark.redis]),
)
"""Both deployments, for ``params=`` / ``parametrize`` (the PostgreSQL one is marked)."""


@dataclass
class Stack:
    """One deployment under test: its settings and the environment its processes get."""

    mode: str
    settings: Settings
    env: dict[str, str]
    data_dir: Path
    cleanup: list[Any] = field(default_factory=list)

    def engine(self) -> sa.Engine:
        return make_engine(self.settings)

    def count(self, model: Any, *where: Any) -> int:
        engine = self.engine()
        try:
            with make_sessionmaker(engine)() as session:
                return int(
                    session.scalar(sa.select(sa.func.count()).select_from(model).where(*where)) or 0
                )
        finally:
            engine.dispose()

    def storage(self) -> Storage:
        """The deployment's store (local directory or S3), as its processes open it."""
        return open_storage(self.settings)

    def token(self, role: str, name: str = "") -> str:
        from backend.cli import create_admin_token

        return create_admin_token(self.settings, role, name or f"test {role}")


def _base_env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("TUBEWATCH_", "AWS_"))}
    env.pop("DATABASE_URL", None)
    env.pop("REDIS_URL", None)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def _settings_env(settings: Settings) -> dict[str, str]:
    env = _base_env()
    env["TUBEWATCH_DATA_DIR"] = str(settings.data_path)
    env["TUBEWATCH_QUEUE_NAME"] = settings.queue_name
    env["TUBEWATCH_HEARTBEAT_INTERVAL_S"] = str(settings.heartbeat_interval_s)
    env["TUBEWATCH_STALE_AFTER_S"] = str(settings.stale_after_s)
    env["TUBEWATCH_RECOVERY_INTERVAL_S"] = str(settings.recovery_interval_s)
    env["TUBEWATCH_TASK_RETRY_BACKOFF_S"] = str(settings.task_retry_backoff_s)
    env["TUBEWATCH_MAX_UPLOAD_BYTES"] = str(settings.max_upload_bytes)
    env["TUBEWATCH_AUTH_FAILURES_PER_MINUTE"] = str(settings.auth_failures_per_minute)
    env["TUBEWATCH_TOKEN_REQUESTS_PER_MINUTE"] = str(settings.token_requests_per_minute)
    env["TUBEWATCH_TASK_TIME_LIMIT_S"] = str(settings.task_time_limit_s)
    env["TUBEWATCH_TASK_KILL_GRACE_S"] = str(settings.task_kill_grace_s)
    env["TUBEWATCH_REQUEUE_QUEUED_AFTER_S"] = str(settings.requeue_queued_after_s)
    if settings.database_url:
        env["DATABASE_URL"] = settings.database_url
    if settings.redis_url:
        env["REDIS_URL"] = settings.redis_url
    if settings.redis_key_prefix:
        env["TUBEWATCH_REDIS_KEY_PREFIX"] = settings.redis_key_prefix
    env["TUBEWATCH_STORAGE"] = settings.storage
    for name in ("s3_bucket", "s3_prefix", "s3_endpoint_url", "s3_region", "s3_access_key_id"):
        if getattr(settings, name):
            env[f"TUBEWATCH_{name.upper()}"] = str(getattr(settings, name))
    if settings.s3_secret_access_key is not None:
        env["TUBEWATCH_S3_SECRET_ACCESS_KEY"] = settings.s3_secret_access_key.get_secret_value()
    env["TUBEWATCH_S3_CACHE_BYTES"] = str(settings.s3_cache_bytes)
    return env


TEST_TIMINGS = dict(
    heartbeat_interval_s=1.0,
    stale_after_s=6.0,
    recovery_interval_s=3.0,
    task_retry_backoff_s=0.5,
    max_upload_bytes=8 * 1024 * 1024,
    # The suites send hundreds of bad tokens on purpose; the throttles have their own tests.
    auth_failures_per_minute=1_000_000,
    token_requests_per_minute=1_000_000,
)


@contextlib.contextmanager
def embedded_stack(
    tmp: Path, migrated: bool = True, storage: dict[str, Any] | None = None
) -> Iterator[Stack]:
    settings = Settings(
        data_dir=tmp,
        database_url=None,
        redis_url=None,
        queue_name=f"tw-test-{uuid.uuid4().hex[:8]}",
        **TEST_TIMINGS,
        **(storage or {}),
    )
    if migrated:
        migrate(settings)
    yield Stack("embedded", settings, _settings_env(settings), settings.data_path)


def _admin_url() -> str:
    url = os.environ.get("DATABASE_URL")
    if not url or not os.environ.get("REDIS_URL"):
        pytest.skip(
            "DATABASE_URL and REDIS_URL are unset: the PostgreSQL + Redis tests need both "
            "(e.g. postgresql+psycopg://user@localhost:5432/db and redis://localhost:6379/0)"
        )
    return url


@contextlib.contextmanager
def postgres_stack(
    tmp: Path, migrated: bool = True, storage: dict[str, Any] | None = None
) -> Iterator[Stack]:
    """A fresh database tw_test_<random> on the DATABASE_URL server, dropped afterwards."""
    tmp.mkdir(parents=True, exist_ok=True)
    admin = make_url(_admin_url()).set(drivername="postgresql+psycopg")
    name = f"tw_test_{uuid.uuid4().hex[:10]}"
    engine = sa.create_engine(admin, isolation_level="AUTOCOMMIT", poolclass=sa.pool.NullPool)
    with engine.connect() as conn:
        conn.execute(sa.text(f'CREATE DATABASE "{name}"'))
    prefix = f"tw-test-{uuid.uuid4().hex[:8]}:"
    settings = Settings(
        data_dir=tmp,
        database_url=admin.set(database=name).render_as_string(hide_password=False),
        redis_url=os.environ["REDIS_URL"],
        redis_key_prefix=prefix,
        queue_name=f"tw-test-{uuid.uuid4().hex[:8]}",
        **TEST_TIMINGS,
        **(storage or {}),
    )
    try:
        if migrated:
            migrate(settings)
        yield Stack("postgres", settings, _settings_env(settings), settings.data_path)
    finally:
        with engine.connect() as conn:
            conn.execute(sa.text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        engine.dispose()
        _drop_redis_keys(os.environ["REDIS_URL"], prefix, settings.queue_name)


def _drop_redis_keys(url: str, prefix: str, queue: str) -> None:
    import redis

    client = redis.Redis.from_url(url)
    try:
        for pattern in (f"{prefix}*", f"{queue}*", f"*{queue}*"):
            for key in client.scan_iter(match=pattern, count=500):
                client.delete(key)
    finally:
        client.close()


@contextlib.contextmanager
def make_stack(
    mode: str, tmp: Path, migrated: bool = True, storage: dict[str, Any] | None = None
) -> Iterator[Stack]:
    """A stack of ``mode``; ``storage``: Settings fields of its store (default: the local
    directory; ``{"storage": "s3", "s3_bucket": ..., ...}`` for an S3 one)."""
    factory = embedded_stack if mode == "embedded" else postgres_stack
    with factory(tmp, migrated, storage) as stack:
        yield stack


# --- worker processes -------------------------------------------------------------------


@dataclass
class WorkerProcess:
    process: subprocess.Popen[bytes]
    hostname: str
    log_path: Path

    def log_tail(self, n: int = 60) -> str:
        if not self.log_path.exists():
            return ""
        return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-n:])

    def stop(self, timeout_s: float = 20.0) -> None:
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()

    def kill(self) -> None:
        """SIGKILL the worker's main process and its pool children (a crash)."""
        import signal

        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.process.pid, signal.SIGKILL)
        self.process.wait()


def start_worker(stack: Stack, concurrency: int = 1, wait: bool = True) -> WorkerProcess:
    from backend.models import WorkerHeartbeat

    hostname = f"tw-test-{uuid.uuid4().hex[:6]}@{socket.gethostname()}"
    log_path = stack.data_dir / f"worker-{hostname.split('@')[0]}.log"
    out = log_path.open("ab")
    process = subprocess.Popen(
        [sys.executable, "-m", "worker", "--concurrency", str(concurrency), "--hostname", hostname],
        env=stack.env,
        cwd=ROOT,
        stdout=out,
        stderr=subprocess.STDOUT,
        start_new_session=True,  # its own process group, so kill() can take the pool too
    )
    worker = WorkerProcess(process, hostname, log_path)
    if wait:
        deadline = time.monotonic() + 90
        while stack.count(WorkerHeartbeat, WorkerHeartbeat.hostname == hostname) == 0:
            if process.poll() is not None or time.monotonic() > deadline:
                worker.stop()
                raise RuntimeError(f"worker did not come up:\n{worker.log_tail()}")
            time.sleep(0.2)
    return worker


# --- HTTP helpers -----------------------------------------------------------------------


def auth(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def cloud_bytes(cloud: PointCloud, suffix: str = ".pcd", tmp: Path | None = None) -> bytes:
    """A cloud written by the core's writer, as the bytes of a file of that format."""
    import tempfile

    with tempfile.TemporaryDirectory(dir=tmp) as d:
        path = Path(d) / f"scan{suffix}"
        write_point_cloud(path, cloud)
        return path.read_bytes()


def upload(
    client: httpx.Client | Any,
    token: str,
    segment_id: int,
    content: bytes,
    *,
    filename: str = "scan.pcd",
    kind: str | None = "reference",
    extra: dict[str, str] | None = None,
) -> httpx.Response:
    data = dict(extra or {})
    if kind is not None:
        data["kind"] = kind
    return client.post(
        f"/api/v1/segments/{segment_id}/scans",
        headers=auth(token),
        files={"file": (filename, io.BytesIO(content), "application/octet-stream")},
        data=data,
    )


def make_segment(client: Any, admin: str, *, start: float = 0.0, end: float = 100.0) -> dict:
    tube = client.post(
        "/api/v1/tubes", headers=auth(admin), json={"name": f"tube-{uuid.uuid4().hex[:8]}"}
    )
    assert tube.status_code == 201, tube.text
    seg = client.post(
        f"/api/v1/tubes/{tube.json()['id']}/segments",
        headers=auth(admin),
        json={"name": "S01", "chainage_start_m": start, "chainage_end_m": end},
    )
    assert seg.status_code == 201, seg.text
    return seg.json()


def wait_for_comparison(
    client: Any, token: str, comparison_id: int, timeout_s: float = 120.0, worker: Any = None
) -> dict:
    deadline = time.monotonic() + timeout_s
    while True:
        r = client.get(f"/api/v1/comparisons/{comparison_id}", headers=auth(token))
        assert r.status_code == 200, r.text
        body = r.json()
        if body["status"] in ("done", "failed"):
            return body
        if time.monotonic() > deadline:
            tail = worker.log_tail() if worker is not None else ""
            raise AssertionError(f"comparison {comparison_id} still {body['status']}:\n{tail}")
        time.sleep(0.2)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def npz_arrays(content: bytes) -> dict[str, np.ndarray]:
    with np.load(io.BytesIO(content)) as data:
        return {k: data[k] for k in data.files}
