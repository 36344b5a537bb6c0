"""Faults survived, with real processes: a worker SIGKILLed mid-comparison, the API killed
mid-upload, PostgreSQL and Redis restarted under load, the disk full during an upload and
during a result write, a comparison past its time budget.

Nothing is mocked: the API is ``tubewatch serve`` (uvicorn), the worker a Celery process, the
database and broker the machine's PostgreSQL and Redis (restarted for real; a finally block
always starts them again), the full disk a small tmpfs mounted for the test.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
import sqlalchemy as sa

from backend.core.broker import COMPARE_TASK, make_celery
from backend.models import Anomaly, Artefact, Comparison, Scan
from tests.backend.scenes import tube_scan
from tests.backend.stack import (
    ROOT,
    Stack,
    WorkerProcess,
    auth,
    cloud_bytes,
    free_port,
    make_segment,
    make_stack,
    postgres_stack,
    start_worker,
    upload,
    wait_for_comparison,
)

pytestmark = pytest.mark.slow

REFERENCE = cloud_bytes(tube_scan(seed=41, length_m=3.0))
CHANGED = cloud_bytes(tube_scan(seed=42, length_m=3.0, changed=True, offset_m=(0.01, 0, 0)))


class Api:
    """``tubewatch serve --workers 0`` as a subprocess on a loopback port."""

    def __init__(self, stack: Stack, env: dict[str, str] | None = None) -> None:
        self.port = free_port()
        self.base = f"http://127.0.0.1:{self.port}"
        self.log = stack.data_dir.parent / f"api-{self.port}.log"
        cmd = [sys.executable, "-m", "backend.cli", "serve", "--port", str(self.port)]
        cmd += ["--no-viewer", "--data-dir", str(stack.data_dir), "--workers", "0", "--migrate"]
        with self.log.open("ab") as out:
            self.process = subprocess.Popen(
                cmd,
                env={**stack.env, **(env or {})},
                cwd=ROOT,
                stdout=out,
                stderr=subprocess.STDOUT,
            )
        deadline = time.monotonic() + 60
        while True:
            assert self.process.poll() is None, self.tail()
            with contextlib.suppress(httpx.HTTPError):
                if httpx.get(f"{self.base}/api/v1/health", timeout=2).status_code in (200, 503):
                    return
            assert time.monotonic() < deadline, self.tail()
            time.sleep(0.2)

    def http(self, token: str) -> httpx.Client:
        return httpx.Client(base_url=self.base, headers=auth(token), timeout=60)

    def tail(self) -> str:
        return self.log.read_text(errors="replace")[-3000:] if self.log.exists() else ""

    def kill(self) -> None:
        self.process.send_signal(signal.SIGKILL)
        self.process.wait()

    def stop(self) -> None:
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(20)
            except subprocess.TimeoutExpired:
                self.kill()


@contextlib.contextmanager
def running(stack: Stack, env: dict[str, str] | None = None) -> Iterator[Api]:
    api = Api(stack, env)
    try:
        yield api
    finally:
        api.stop()


def _with_env(stack: Stack, **env: str) -> Stack:
    return dataclasses.replace(stack, env={**stack.env, **env})


def _anomaly_indices(stack: Stack, comparison_id: int) -> list[int]:
    engine = stack.engine()
    try:
        with engine.connect() as conn:
            return list(
                conn.scalars(sa.select(Anomaly.index).where(Anomaly.comparison_id == comparison_id))
            )
    finally:
        engine.dispose()


# --- the worker killed mid-comparison --------------------------------------------------


@pytest.mark.postgres
@pytest.mark.redis
def test_a_worker_killed_mid_comparison_finishes_the_job_once(tmp_path: Path) -> None:
    with postgres_stack(tmp_path / "pg") as stack:
        admin, mover, operator = (stack.token(r) for r in ("admin", "mover", "operator"))
        worker = start_worker(stack)
        try:
            with running(stack) as api, api.http(admin) as http:
                seg = make_segment(http, admin)
                assert upload(http, mover, seg["id"], REFERENCE).status_code == 201
                r = upload(http, mover, seg["id"], CHANGED, kind="comparison")
                cid = r.json()["comparison"]["id"]
                deadline = time.monotonic() + 60
                while True:  # past loading: the core is at work
                    job = http.get(f"/api/v1/comparisons/{cid}", headers=auth(operator)).json()
                    if job["status"] == "running" and job["stage"] not in ("starting", "load"):
                        break
                    assert job["status"] in ("queued", "running"), job
                    assert time.monotonic() < deadline, worker.log_tail()
                    time.sleep(0.05)
                worker.kill()  # SIGKILL, main process and pool: nobody finishes or releases it
                worker = start_worker(stack)
                done = wait_for_comparison(http, operator, cid, timeout_s=120, worker=worker)
                assert done["status"] == "done" and done["attempts"] == 2, done
                indices = _anomaly_indices(stack, cid)
                assert len(indices) == len(set(indices)) == done["anomaly_count"]
                assert stack.count(Comparison, Comparison.scan_id == r.json()["id"]) == 1
                engine = stack.engine()
                with engine.connect() as conn:
                    names = sorted(
                        conn.execute(
                            sa.select(Artefact.name).where(Artefact.comparison_id == cid)
                        ).scalars()
                    )
                engine.dispose()
                assert names == ["decision", "tube", "viewer"]  # each once
        finally:
            worker.stop()


# --- the API killed mid-upload ----------------------------------------------------------


def _send_part_of_an_upload(
    port: int, token: str, segment_id: int, content: bytes
) -> socket.socket:
    boundary = "tw-" + uuid.uuid4().hex
    body = (
        (
            f'--{boundary}\r\nContent-Disposition: form-data; name="kind"\r\n\r\nreference\r\n'
            f'--{boundary}\r\nContent-Disposition: form-data; name="file"; filename="k.pcd"\r\n\r\n'
        ).encode()
        + content
        + f"\r\n--{boundary}--\r\n".encode()
    )
    s = socket.create_connection(("127.0.0.1", port))
    s.sendall(
        (
            f"POST /api/v1/segments/{segment_id}/scans HTTP/1.1\r\nHost: 127.0.0.1\r\n"
            f"Authorization: Bearer {token}\r\nContent-Length: {len(body)}\r\n"
            f"Content-Type: multipart/form-data; boundary={boundary}\r\n\r\n"
        ).encode()
    )
    s.sendall(body[: len(body) // 2])
    return s


def test_the_api_killed_mid_upload_leaves_no_scan_and_no_orphan(tmp_path: Path) -> None:
    with make_stack("embedded", tmp_path / "emb") as stack:
        admin, mover = stack.token("admin"), stack.token("mover")
        big = cloud_bytes(tube_scan(seed=43, length_m=6.0))
        storage = stack.storage()
        with running(stack) as api, api.http(admin) as http:
            seg = make_segment(http, admin)
            conn = _send_part_of_an_upload(api.port, mover, seg["id"], big)
            deadline = time.monotonic() + 30
            while not any(p.stat().st_size > 0 for p in storage.tmp_dir.iterdir()):
                assert time.monotonic() < deadline, api.tail()
                time.sleep(0.05)
            api.kill()
            conn.close()
        assert stack.count(Scan) == 0 and storage.files("scans") == []
        assert len(list(storage.tmp_dir.iterdir())) == 1  # the killed process's temp file
        time.sleep(1.5)
        with running(stack, {"TUBEWATCH_TMP_MAX_AGE_S": "1"}) as api, api.http(admin) as http:
            assert list(storage.tmp_dir.iterdir()) == [], "the orphan is swept at start-up"
            r = upload(http, mover, seg["id"], big)
            assert r.status_code == 201, r.text
        assert stack.count(Scan) == 1 and len(storage.files("scans")) == 1


# --- PostgreSQL and Redis restarted under load ------------------------------------------


def _pg_restart() -> None:
    version = sorted(os.listdir("/etc/postgresql"))[0]
    subprocess.run(
        ["pg_ctlcluster", "--skip-systemctl-redirect", version, "main", "restart"],
        check=True,
        timeout=120,
    )


def _redis_up() -> bool:
    return (
        subprocess.run(["redis-cli", "-h", "127.0.0.1", "ping"], capture_output=True).returncode
        == 0
    )


def _redis_start() -> None:
    if _redis_up():
        return
    os.makedirs("/var/lib/redis", exist_ok=True)
    os.makedirs("/var/log/redis", exist_ok=True)
    subprocess.run(
        ["redis-server", "--daemonize", "yes", "--bind", "127.0.0.1", "-::1", "--port", "6379",
         "--save", "", "--appendonly", "no", "--dir", "/var/lib/redis",
         "--logfile", "/var/log/redis/ci.log"],
        check=True, timeout=30,
    )  # fmt: skip
    for _ in range(100):
        if _redis_up():
            return
        time.sleep(0.1)


def _redis_restart() -> None:
    subprocess.run(["redis-cli", "-h", "127.0.0.1", "shutdown", "nosave"], capture_output=True)
    time.sleep(0.5)
    _redis_start()


def _pg_ensure_up() -> None:
    if subprocess.run(["pg_isready", "-q", "-h", "127.0.0.1"]).returncode != 0:
        version = sorted(os.listdir("/etc/postgresql"))[0]
        subprocess.run(
            ["pg_ctlcluster", "--skip-systemctl-redirect", version, "main", "start"], timeout=120
        )
    for _ in range(60):
        if subprocess.run(["pg_isready", "-q", "-h", "127.0.0.1"]).returncode == 0:
            return
        time.sleep(0.5)


def _retrying_upload(http: httpx.Client, mover: str, segment_id: int, content: bytes) -> int:
    """Upload until an answer says it is stored (a client does so through an outage)."""
    deadline = time.monotonic() + 120
    while True:
        try:
            r = upload(http, mover, segment_id, content, kind="comparison")
            if r.status_code in (200, 201):
                return int(r.json()["id"])
            assert r.status_code >= 500 or r.status_code == 429, r.text
        except httpx.HTTPError:
            pass
        assert time.monotonic() < deadline, "the upload never got through"
        time.sleep(0.3)


@pytest.mark.postgres
@pytest.mark.redis
def test_postgres_and_redis_restarted_under_load_lose_nothing(tmp_path: Path) -> None:
    segments = 6
    with postgres_stack(tmp_path / "pg") as base:
        stack = _with_env(base, TUBEWATCH_REQUEUE_QUEUED_AFTER_S="4")
        admin, mover, operator = (stack.token(r) for r in ("admin", "mover", "operator"))
        worker: WorkerProcess | None = None
        try:
            worker = start_worker(stack)
            with running(stack) as api, api.http(admin) as http:
                segs = [
                    make_segment(http, admin, start=100.0 * i, end=100.0 * i + 50)
                    for i in range(segments)
                ]
                for seg in segs:
                    assert upload(http, mover, seg["id"], REFERENCE).status_code == 201
                scans: list[int] = []
                errors: list[BaseException] = []

                def load() -> None:
                    try:
                        for i, seg in enumerate(segs):
                            scan = cloud_bytes(tube_scan(seed=50 + i, length_m=3.0))
                            scans.append(_retrying_upload(http, mover, seg["id"], scan))
                    except BaseException as exc:
                        errors.append(exc)

                thread = threading.Thread(target=load)
                thread.start()
                while len(scans) < 2:
                    time.sleep(0.05)
                _pg_restart()
                while len(scans) < 4 and thread.is_alive():
                    time.sleep(0.05)
                _redis_restart()
                thread.join(180)
                assert not errors, errors
                assert len(scans) == segments
                deadline = time.monotonic() + 240
                while True:
                    with contextlib.suppress(httpx.HTTPError):
                        jobs = [
                            http.get(
                                f"/api/v1/segments/{s['id']}/comparisons", headers=auth(operator)
                            ).json()
                            for s in segs
                        ]
                        if all(
                            j.get("count") == 1 and j["data"][0]["status"] == "done" for j in jobs
                        ):
                            break
                    assert time.monotonic() < deadline, (jobs, worker.log_tail())
                    time.sleep(0.5)
            assert (
                stack.count(Scan, Scan.kind == "comparison") == segments
            )  # none lost, none doubled
            assert stack.count(Comparison) == segments
            for job in jobs:
                indices = _anomaly_indices(stack, job["data"][0]["id"])
                assert len(indices) == len(set(indices))
        finally:
            _pg_ensure_up()
            _redis_start()
            if worker is not None:
                worker.stop()


@pytest.mark.postgres
@pytest.mark.redis
def test_a_worker_holding_messages_when_redis_restarts_comes_back_and_runs_the_next_job(
    tmp_path: Path,
) -> None:
    with postgres_stack(tmp_path / "pg") as stack:
        admin, mover, operator = (stack.token(r) for r in ("admin", "mover", "operator"))
        worker = start_worker(stack)
        try:
            # Messages the worker holds unacknowledged (as retries waiting for their countdown
            # are): closing the connection Redis dropped restores them through a connection
            # already torn down (kombu), and Celery stops on an "Unrecoverable error".
            celery = make_celery(stack.settings)
            for i in range(3):
                celery.send_task(
                    COMPARE_TASK, args=[900_000 + i], queue=stack.settings.queue_name, countdown=60
                )
            deadline = time.monotonic() + 30
            while worker.log_path.read_text(errors="replace").count(" received") < 3:
                assert time.monotonic() < deadline, worker.log_tail()
                time.sleep(0.1)
            _redis_restart()
            deadline = time.monotonic() + 60
            while worker.log_path.read_text(errors="replace").count("ready on queue") < 2:
                assert worker.process.poll() is None, worker.log_tail()
                assert time.monotonic() < deadline, worker.log_tail()
                time.sleep(0.2)
            log = worker.log_path.read_text(errors="replace")
            assert "Unrecoverable error" in log and "starting it again" in log, log[-3000:]
            assert worker.process.poll() is None  # the same process, started afresh
            with running(stack) as api, api.http(admin) as http:
                seg = make_segment(http, admin)
                assert upload(http, mover, seg["id"], REFERENCE).status_code == 201
                r = upload(http, mover, seg["id"], CHANGED, kind="comparison")
                cid = r.json()["comparison"]["id"]
                done = wait_for_comparison(http, operator, cid, timeout_s=120, worker=worker)
                assert done["status"] == "done", done
        finally:
            _redis_start()
            worker.stop()


# --- the disk full -----------------------------------------------------------------------


@contextlib.contextmanager
def small_disk(path: Path, size_mb: int) -> Iterator[Path]:
    path.mkdir(parents=True, exist_ok=True)
    done = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size_mb}m", "tmpfs", str(path)], capture_output=True
    )
    if done.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here: {done.stderr.decode()[:200]}")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], check=False)


def fill(folder: Path, leave_bytes: int) -> Path:
    """A file taking all the free space of ``folder``'s file system but ``leave_bytes``."""
    stats = os.statvfs(folder)
    free = stats.f_bavail * stats.f_frsize
    filler = folder / "filler.bin"
    with filler.open("wb") as f:
        chunk = b"\0" * (1 << 20)
        left = max(free - leave_bytes, 0)
        while left > 0:
            try:
                f.write(chunk[: min(left, len(chunk))])
            except OSError:
                break
            left -= len(chunk)
    return filler


@pytest.mark.postgres
@pytest.mark.redis
def test_a_full_disk_during_an_upload_and_a_result_write_is_clear_and_consistent(
    tmp_path: Path,
) -> None:
    with small_disk(tmp_path / "disk", 48) as disk, postgres_stack(disk / "data") as stack:
        admin, mover, operator = (stack.token(r) for r in ("admin", "mover", "operator"))
        storage = stack.storage()
        with running(stack) as api, api.http(admin) as http:
            seg = make_segment(http, admin)
            filler = fill(stack.data_dir, 300_000)
            r = upload(http, mover, seg["id"], REFERENCE)
            assert r.status_code == 507, r.text
            assert r.json()["type"] == "urn:tubewatch:problem:storage-full"
            assert "full" in r.json()["detail"]
            assert stack.count(Scan) == 0 and storage.files("scans") == []
            assert list(storage.tmp_dir.iterdir()) == []
            filler.unlink()
            assert upload(http, mover, seg["id"], REFERENCE).status_code == 201
            r = upload(http, mover, seg["id"], CHANGED, kind="comparison")
            cid = r.json()["comparison"]["id"]
            filler = fill(stack.data_dir, 100_000)  # the scans fit; the results will not
            worker = start_worker(stack)
            try:
                job = wait_for_comparison(http, operator, cid, timeout_s=120, worker=worker)
                assert job["status"] == "failed" and "full" in job["error"], job
                assert stack.count(Artefact, Artefact.comparison_id == cid) == 0
                assert _anomaly_indices(stack, cid) == []
                assert storage.files("artefacts") == [] and list(storage.tmp_dir.iterdir()) == []
                filler.unlink()
                again = http.post(
                    f"/api/v1/segments/{seg['id']}/comparisons",
                    headers=auth(operator),
                    json={"scan_id": r.json()["id"]},
                )
                done = wait_for_comparison(http, operator, again.json()["id"], 120, worker)
                assert done["status"] == "done", done
            finally:
                worker.stop()


# --- a comparison past its time budget ----------------------------------------------------


def test_a_comparison_past_its_time_budget_is_failed_and_the_next_one_runs(tmp_path: Path) -> None:
    with make_stack("embedded", tmp_path / "emb") as base:
        budget = "4"
        stack = _with_env(
            base,
            TUBEWATCH_TASK_TIME_LIMIT_S=budget,
            TUBEWATCH_TASK_KILL_GRACE_S="4",
            TUBEWATCH_MAX_UPLOAD_BYTES=str(64 * 1024 * 1024),
        )
        admin, mover, operator = (stack.token(r) for r in ("admin", "mover", "operator"))
        # A 120 m pair (4.3 M points a scan, 52 MB a file): `compare` alone takes about 10 s
        # on a quiet two-core machine, 2.5 times the budget (a 30 m pair took 2.9 s once the
        # pipeline got faster, and finished inside it).
        long_ref = cloud_bytes(tube_scan(seed=44, length_m=120.0))
        long_cmp = cloud_bytes(tube_scan(seed=45, length_m=120.0, offset_m=(0.01, 0, 0)))
        short_ref = cloud_bytes(tube_scan(seed=46, length_m=0.6))
        short_cmp = cloud_bytes(tube_scan(seed=47, length_m=0.6))
        worker = start_worker(stack)
        try:
            with running(stack) as api, api.http(admin) as http:
                slow, quick = (
                    make_segment(http, admin),
                    make_segment(http, admin, start=200, end=300),
                )
                for seg, ref in ((slow, long_ref), (quick, short_ref)):
                    assert upload(http, mover, seg["id"], ref).status_code == 201
                first = upload(http, mover, slow["id"], long_cmp, kind="comparison").json()
                second = upload(http, mover, quick["id"], short_cmp, kind="comparison").json()
                job = wait_for_comparison(http, operator, first["comparison"]["id"], 120, worker)
                assert job["status"] == "failed", job
                assert f"time budget of {budget} s" in job["error"], job["error"]
                nxt = wait_for_comparison(http, operator, second["comparison"]["id"], 120, worker)
                assert nxt["status"] == "done", (nxt, worker.log_tail())
        finally:
            worker.stop()
    shutil.rmtree(tmp_path / "emb", ignore_errors=True)
