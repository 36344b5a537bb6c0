"""Object storage against a real S3 API server: moto's standalone server, started here as a
process on a free port, with authentication on (an IAM user's keys; wrong keys are refused).

- The store's contract, the same test for both backends: put, the same content stored once,
  local copies, streamed reads, removal, a missing object, names that would leave the store.
- Bad settings and a bad store: no bucket, a bucket that does not exist, wrong credentials, an
  unreachable endpoint: clear errors, readiness 503, nothing stored lost or left behind.
- One deployment on S3 (PostgreSQL + Redis, the API as ``tubewatch serve``, a Celery worker
  with a data directory of its own, so nothing can pass between them on local disk): an
  upload, a comparison whose scans and artefacts live in the bucket, the viewer's data read
  through the API as the viewer reads it, a mover's stream cut into a scan stored in S3.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib.util
import json
import os
import socket
import subprocess
import sys
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import httpx
import pytest
from fastapi.testclient import TestClient

from backend.api.app import create_app
from backend.core.db import migrate
from backend.core.settings import Settings
from backend.core.storage import (
    STREAM_CHUNK,
    LocalStorage,
    S3Storage,
    Storage,
    StorageUnavailableError,
    StoredFileMissingError,
)
from tests.backend.scenes import OBSTACLE, tube_scan
from tests.backend.stack import (
    ROOT,
    Stack,
    WorkerProcess,
    auth,
    cloud_bytes,
    free_port,
    make_segment,
    make_stack,
    start_worker,
    upload,
    wait_for_comparison,
)

REGION = "us-east-1"


@dataclass(frozen=True)
class S3Server:
    """A running moto server: where it listens, a valid key pair, and a bucket made for us."""

    endpoint_url: str
    access_key_id: str
    secret_access_key: str
    bucket: str

    def storage(self, spool: Path, **overrides: Any) -> S3Storage:
        """A store on this server under a prefix of its own (tests do not see each other's)."""
        args: dict[str, Any] = dict(
            prefix=f"t-{uuid.uuid4().hex[:8]}",
            endpoint_url=self.endpoint_url,
            region=REGION,
            access_key_id=self.access_key_id,
            secret_access_key=self.secret_access_key,
        )
        args.update(overrides)
        bucket = args.pop("bucket", self.bucket)
        return S3Storage(spool, bucket, **args)

    def settings_fields(self, **overrides: Any) -> dict[str, Any]:
        fields: dict[str, Any] = dict(
            storage="s3",
            s3_bucket=self.bucket,
            s3_prefix=f"deploy-{uuid.uuid4().hex[:8]}/",
            s3_endpoint_url=self.endpoint_url,
            s3_region=REGION,
            s3_access_key_id=self.access_key_id,
            s3_secret_access_key=self.secret_access_key,
        )
        fields.update(overrides)
        return fields


def _client(endpoint: str, service: str, key_id: str, secret: str) -> Any:
    import boto3

    return boto3.session.Session().client(
        service,
        endpoint_url=endpoint,
        region_name=REGION,
        aws_access_key_id=key_id,
        aws_secret_access_key=secret,
    )


@pytest.fixture(scope="session")
def s3_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[S3Server]:
    """moto's server as a process; its first three requests (the IAM user, its key and its
    policy) go unauthenticated, every later one must be signed by that key."""
    if importlib.util.find_spec("moto") is None or importlib.util.find_spec("flask") is None:
        pytest.skip("moto[server] is not installed: the S3 tests need its standalone server")
    port = free_port()
    log = tmp_path_factory.mktemp("moto") / "moto.log"
    env = {k: v for k, v in os.environ.items() if not k.startswith("AWS_")}
    env["INITIAL_NO_AUTH_ACTION_COUNT"] = "3"
    with log.open("ab") as out:
        process = subprocess.Popen(
            [sys.executable, "-c", "from moto.server import main; main()", "-p", str(port)],
            env=env,
            cwd=ROOT,
            stdout=out,
            stderr=subprocess.STDOUT,
        )
    try:
        deadline = time.monotonic() + 30
        while True:  # a bare TCP connect: an HTTP request would spend an unauthenticated action
            assert process.poll() is None, log.read_text()
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
                break
            except OSError:
                assert time.monotonic() < deadline, log.read_text()
                time.sleep(0.05)
        endpoint = f"http://127.0.0.1:{port}"
        iam = _client(endpoint, "iam", "bootstrap", "bootstrap")
        iam.create_user(UserName="tubewatch")
        key = iam.create_access_key(UserName="tubewatch")["AccessKey"]
        policy = {"Version": "2012-10-17", "Statement": [{"Effect": "Allow", "Action": "s3:*",
                                                           "Resource": "*"}]}  # fmt: skip
        iam.put_user_policy(
            UserName="tubewatch", PolicyName="s3", PolicyDocument=json.dumps(policy)
        )
        server = S3Server(endpoint, key["AccessKeyId"], key["SecretAccessKey"], "tubewatch-test")
        _client(endpoint, "s3", server.access_key_id, server.secret_access_key).create_bucket(
            Bucket=server.bucket
        )
        yield server
    finally:
        process.terminate()
        try:
            process.wait(10)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()


# --- the contract, both backends --------------------------------------------------------


@pytest.fixture(params=["local", "s3"])
def store(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[Storage]:
    if request.param == "local":
        yield LocalStorage(tmp_path / "data")
    else:
        server: S3Server = request.getfixturevalue("s3_server")
        yield server.storage(tmp_path / "spool", cache_bytes=64 * 1024 * 1024)


def _writer(payload: bytes) -> Callable[[Path], None]:
    return lambda path: path.write_bytes(payload)


def test_the_store_keeps_content_once_streams_it_and_refuses_names_outside(
    store: Storage,
) -> None:
    payload = bytes(range(256)) * (10 * 1024 + 3)  # 2.5 MiB: several chunks when streamed
    sha = hashlib.sha256(payload).hexdigest()
    first = store.write("artefacts", ".bin", _writer(payload))
    assert first.created and first.sha256 == sha and first.size_bytes == len(payload)
    assert first.path == f"artefacts/{sha[:2]}/{sha}.bin"
    again = store.write("artefacts", ".bin", _writer(payload))
    assert not again.created and again.path == first.path
    assert store.files("artefacts") == [first.path]  # one object for the same content
    assert list(store.tmp_dir.iterdir()) == []  # temp files moved or removed, none left

    with store.local_copy(first.path) as path:
        assert path.suffix == ".bin" and hashlib.sha256(path.read_bytes()).hexdigest() == sha
    stream = store.open_stream(first.path)
    try:
        chunks = list(stream.chunks)
    finally:
        stream.close()
    assert stream.size_bytes == len(payload) and b"".join(chunks) == payload
    assert len(chunks) >= 3 and max(len(c) for c in chunks) <= STREAM_CHUNK  # never whole

    for bad in ("../../etc/passwd", "/etc/passwd", "scans/../../x", "scans//x", "a\\b"):
        with pytest.raises(ValueError, match="leaves the store"):
            store.exists(bad)
        with pytest.raises(ValueError, match="leaves the store"), store.local_copy(bad):
            pass


def test_a_removed_or_never_stored_file_is_missing_cached_or_not(store: Storage) -> None:
    stored = store.write("scans", ".pcd", _writer(b"a scan's bytes"))
    with store.local_copy(stored.path) as path:
        assert path.read_bytes() == b"a scan's bytes"  # (S3: now in the local cache too)
    store.remove(stored.path)
    store.remove(stored.path)  # removing twice is no error
    assert not store.exists(stored.path) and store.files("scans") == []
    with pytest.raises(StoredFileMissingError, match="is missing from"):  # noqa: SIM117
        with store.local_copy(stored.path):
            pass
    with pytest.raises(StoredFileMissingError):
        store.open_stream(stored.path)
    assert isinstance(StoredFileMissingError("x"), FileNotFoundError)
    assert list(store.tmp_dir.iterdir()) == []


def test_s3_puts_from_disk_and_reads_into_a_bounded_cache(
    s3_server: S3Server, tmp_path: Path
) -> None:
    """Two 3 MiB objects in a 4 MiB cache: the first read one is evicted for the second; the
    file handed out stays whole while the cache changes under it."""
    store = s3_server.storage(tmp_path / "spool", cache_bytes=4 * 1024 * 1024)
    a = store.write("scans", ".pcd", _writer(b"a" * (3 << 20)))
    b = store.write("scans", ".pcd", _writer(b"b" * (3 << 20)))
    store.clear_cache()
    with store.local_copy(a.path) as held:
        with store.local_copy(b.path) as other:
            assert other.read_bytes()[:1] == b"b"
        cached = sorted(p.name for p in store.cache_dir.rglob("*") if p.is_file())
        assert cached == [Path(b.path).name]  # a went out, the most recently used stayed
        assert held.stat().st_size == 3 << 20 and held.read_bytes()[-1:] == b"a"
    assert not held.exists() and list(store.tmp_dir.iterdir()) == []
    # Another process (its own spool and cache) removes b: missing here too, cached or not.
    s3_server.storage(tmp_path / "other", prefix=store.prefix).remove(b.path)
    assert (store.cache_dir / b.path).is_file()
    with pytest.raises(StoredFileMissingError), store.local_copy(b.path):
        pass
    # Without a cache every local copy is a temp download, removed afterwards.
    plain = s3_server.storage(tmp_path / "plain", prefix=store.prefix, cache_bytes=0)
    with plain.local_copy(a.path) as path:
        assert path.parent == plain.tmp_dir and path.stat().st_size == 3 << 20
    assert list(plain.tmp_dir.iterdir()) == [] and not plain.cache_dir.exists()


# --- bad settings and a bad store --------------------------------------------------------


def test_s3_settings_name_what_is_missing_or_wrong() -> None:
    with pytest.raises(ValueError, match="TUBEWATCH_STORAGE=s3 needs TUBEWATCH_S3_BUCKET"):
        Settings(storage="s3")
    with pytest.raises(ValueError, match="TUBEWATCH_S3_BUCKET 'No_Such' is not a bucket name"):
        Settings(storage="s3", s3_bucket="No_Such")
    with pytest.raises(ValueError, match="TUBEWATCH_S3_PREFIX"):
        Settings(storage="s3", s3_bucket="tubewatch", s3_prefix="a/../b")
    with pytest.raises(ValueError, match="both the S3 access key id and its secret"):
        Settings(storage="s3", s3_bucket="tubewatch", s3_access_key_id="only-the-id")
    with pytest.raises(ValueError, match="S3 secret key is an example one"):
        Settings(
            environment="production",
            storage="s3",
            s3_bucket="tubewatch",
            s3_access_key_id="minioadmin",
            s3_secret_access_key="minioadmin",
        )
    assert Settings(storage="s3", s3_bucket="tubewatch").s3_cache_bytes > 0


def test_wrong_credentials_or_a_missing_bucket_are_named_and_lose_nothing(
    s3_server: S3Server, tmp_path: Path
) -> None:
    good = s3_server.storage(tmp_path / "spool")
    kept = good.write("scans", ".pcd", _writer(b"stored before"))
    wrong = s3_server.storage(
        tmp_path / "wrong", prefix=good.prefix, secret_access_key="not-the-secret"
    )
    with pytest.raises(StorageUnavailableError, match="refused.*check the credentials") as err:
        wrong.check()
    assert err.value.misconfigured
    temp = wrong.temp_path(".pcd")
    temp.write_bytes(b"stored before")  # the same content, so a PUT would overwrite it
    with pytest.raises(StorageUnavailableError, match="credentials"):
        wrong.put(temp, "scans", ".pcd")
    with pytest.raises(StorageUnavailableError, match="credentials"), wrong.local_copy(kept.path):
        pass
    with pytest.raises(StorageUnavailableError, match="credentials"):
        wrong.remove(kept.path)

    nowhere = s3_server.storage(tmp_path / "nowhere", bucket="no-such-bucket")
    with pytest.raises(StorageUnavailableError, match="'no-such-bucket' does not exist"):
        nowhere.check()
    # Not "missing": a missing bucket is not a missing file (a HEAD says 404 to both).
    with (
        pytest.raises(StorageUnavailableError, match="does not exist"),
        nowhere.local_copy(kept.path),
    ):
        pass
    with pytest.raises(StorageUnavailableError, match="does not exist"):
        nowhere.write("scans", ".pcd", _writer(b"new"))
    assert list(nowhere.tmp_dir.iterdir()) == []

    with good.local_copy(kept.path) as path:  # what was stored is still there, unchanged
        assert path.read_bytes() == b"stored before"
    assert good.check().startswith("ok (s3 s3://tubewatch-test/t-")


def test_the_api_refuses_to_start_on_a_missing_bucket_and_is_not_ready_when_unreachable(
    s3_server: S3Server, tmp_path: Path
) -> None:
    missing = Settings(data_dir=tmp_path / "a", **s3_server.settings_fields(s3_bucket="gone-1"))
    migrate(missing)
    with pytest.raises(RuntimeError, match="cannot start: .*'gone-1' does not exist"):  # noqa: SIM117
        with TestClient(create_app(missing)):
            pass

    # Unreachable (nothing listens there): it starts, not ready, and an upload stores nothing.
    down = Settings(
        data_dir=tmp_path / "b",
        **s3_server.settings_fields(s3_endpoint_url=f"http://127.0.0.1:{free_port()}"),
    )
    migrate(down)
    from backend.cli import create_admin_token

    admin, mover = create_admin_token(down, "admin"), create_admin_token(down, "mover")
    with TestClient(create_app(down)) as client:
        r = client.get("/api/v1/health/ready", headers=auth(admin))
        assert r.status_code == 503 and r.json()["status"] == "not ready", r.text
        assert r.json()["details"]["storage"].startswith("unavailable: object store")
        assert "unreachable at http://127.0.0.1:" in r.json()["details"]["storage"]
        assert client.get("/api/v1/health/ready").json() == {"status": "not ready"}
        seg = make_segment(client, admin)
        r = upload(client, mover, seg["id"], cloud_bytes(tube_scan(seed=9)))
        assert r.status_code == 503, r.text
        assert r.json()["type"] == "urn:tubewatch:problem:storage-unavailable"
        assert "127.0.0.1" not in r.json()["detail"]  # where the store is: for admins only
        assert client.get(f"/api/v1/segments/{seg['id']}", headers=auth(admin)).json()[
            "reference_scan_id"
        ] is None  # fmt: skip
    assert list((tmp_path / "b" / "tmp").iterdir()) == []


# --- one deployment on S3 ----------------------------------------------------------------


@dataclass
class S3Deployment:
    stack: Stack
    base: str
    tokens: dict[str, str]
    worker: WorkerProcess
    worker_dir: Path
    api_log: Path

    def http(self) -> httpx.Client:
        return httpx.Client(base_url=self.base, timeout=120.0)


def _serve(stack: Stack, port: int, log: Path) -> subprocess.Popen[bytes]:
    """``tubewatch serve`` as a user starts it, its worker left out (ours has its own disk)."""
    cmd = [sys.executable, "-m", "backend.cli", "serve", "--port", str(port), "--no-viewer"]
    cmd += ["--data-dir", str(stack.data_dir), "--workers", "0"]
    with log.open("ab") as out:
        return subprocess.Popen(cmd, env=stack.env, cwd=ROOT, stdout=out, stderr=subprocess.STDOUT)


@pytest.fixture(scope="module")
def deployment(
    s3_server: S3Server, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[S3Deployment]:
    tmp = tmp_path_factory.mktemp("s3-deployment")
    storage = s3_server.settings_fields(s3_cache_bytes=64 * 1024 * 1024)
    with make_stack("postgres", tmp / "api", storage=storage) as stack:
        worker_dir = tmp / "worker"
        worker_dir.mkdir()
        # The worker's own data directory: scans can reach it through the bucket only.
        on_its_own = replace(stack, env={**stack.env, "TUBEWATCH_DATA_DIR": str(worker_dir)},
                             data_dir=worker_dir)  # fmt: skip
        worker = start_worker(on_its_own)
        port, log = free_port(), tmp / "serve.log"
        api = _serve(stack, port, log)
        try:
            base = f"http://127.0.0.1:{port}"
            tokens = {role: stack.token(role) for role in ("mover", "operator", "admin")}
            deadline = time.monotonic() + 90
            while True:
                assert api.poll() is None, log.read_text()[-3000:]
                with contextlib.suppress(httpx.HTTPError, ValueError, KeyError):
                    # The worker count is an admin's detail.
                    health = httpx.get(
                        f"{base}/api/v1/health", headers=auth(tokens["admin"]), timeout=2
                    ).json()
                    if health["status"] == "ok" and health["workers"] >= 1:
                        break
                assert time.monotonic() < deadline, log.read_text()[-3000:]
                time.sleep(0.3)
            yield S3Deployment(stack, base, tokens, worker, worker_dir, log)
        finally:
            api.terminate()
            try:
                api.wait(30)
            except subprocess.TimeoutExpired:
                api.kill()
            worker.stop()


REFERENCE = cloud_bytes(tube_scan(seed=1))
CHANGED = cloud_bytes(tube_scan(seed=2, changed=True, offset_m=(0.02, 0.01, -0.005)))


def _local_files(root: Path, category: str) -> list[Path]:
    return (
        [p for p in (root / category).rglob("*") if p.is_file()]
        if (root / category).is_dir()
        else []
    )


def test_an_upload_a_comparison_and_the_viewer_all_go_through_the_bucket(
    deployment: S3Deployment,
) -> None:
    d, tokens = deployment, deployment.tokens
    store = d.stack.storage()
    assert isinstance(store, S3Storage)
    with d.http() as http:
        ready = http.get("/api/v1/health/ready", headers=auth(tokens["admin"])).json()
        assert ready["details"]["storage"] == f"ok (s3 {store.where})", ready

        # An upload: stored in the bucket, nothing left in the API's tmp, no local scans.
        seg = make_segment(http, tokens["admin"], end=50.0)
        ref = upload(http, tokens["mover"], seg["id"], REFERENCE, kind="reference")
        assert ref.status_code == 201, ref.text
        sha = ref.json()["sha256"]
        assert f"scans/{sha[:2]}/{sha}.pcd" in store.files("scans")
        assert list(store.tmp_dir.iterdir()) == []
        other = make_segment(http, tokens["admin"], start=100.0, end=150.0)
        again = upload(http, tokens["mover"], other["id"], REFERENCE, kind="reference")
        assert again.status_code == 201 and again.json()["id"] != ref.json()["id"], again.text
        assert store.files("scans") == [f"scans/{sha[:2]}/{sha}.pcd"]  # one object, two scans
        got = http.get(f"/api/v1/scans/{ref.json()['id']}/file", headers=auth(tokens["operator"]))
        assert got.status_code == 200 and got.content == REFERENCE  # streamed from S3
        assert got.headers["content-length"] == str(len(REFERENCE))
        assert (
            got.headers["content-disposition"]
            == f'attachment; filename="scan-{ref.json()["id"]}.pcd"'
        )

        # A comparison by the worker, which reads both scans from the bucket.
        cmp = upload(http, tokens["mover"], seg["id"], CHANGED, kind="comparison")
        assert cmp.status_code == 201 and cmp.json()["comparison_queued"], cmp.text
        job = wait_for_comparison(
            http, tokens["operator"], cmp.json()["comparison"]["id"], worker=d.worker
        )
        assert job["status"] == "done", job
        anomalies = http.get(
            f"/api/v1/comparisons/{job['id']}/anomalies", headers=auth(tokens["operator"])
        ).json()["data"]
        assert any(abs(a["centroid"][0] - OBSTACLE.centre[0]) < 0.3 for a in anomalies), (
            anomalies
        )  # the obstacle is found from scans that came out of S3
        artefacts = store.files("artefacts")
        assert len(artefacts) >= 3, artefacts  # viewer, decision, tube
        for root in (d.stack.data_dir, d.worker_dir):  # nothing stored on either local disk
            assert _local_files(root, "scans") == [] and _local_files(root, "artefacts") == []

        # The viewer's data, read as the viewer reads it: session and NPZ by ticket, over HTTP.
        from frontend.api import ViewerApi

        link = http.post(
            f"/api/v1/comparisons/{job['id']}/viewer-link", headers=auth(tokens["operator"])
        )
        assert link.status_code == 201, link.text
        api = ViewerApi(d.base)
        try:
            data = api.load(link.json()["ticket"])
        finally:
            api.close()
        assert data.session["comparison"]["id"] == job["id"]
        viewer_path = next(p for p in artefacts if data.session["viewer_sha256"] in p)
        with store.local_copy(viewer_path) as path:
            from tubewatch.io.viewer import ViewerArtefact

            stored = ViewerArtefact.read(path)
        assert data.artefact.comparison_points.shape == stored.comparison_points.shape
        assert len(data.artefact.comparison_points) > 1000
        npz = http.get(
            f"/api/v1/comparisons/{job['id']}/viewer.npz", headers=auth(tokens["operator"])
        )
        assert hashlib.sha256(npz.content).hexdigest() == npz.headers["x-content-sha256"]

        # What the API itself reads from artefacts: the profile, and an export it stores.
        profile = http.get(
            f"/api/v1/comparisons/{job['id']}/deviation-profile", headers=auth(tokens["operator"])
        )
        assert profile.status_code == 200 and profile.json()["points"] > 1000, profile.text
        ply = http.get(
            f"/api/v1/comparisons/{job['id']}/export.ply", headers=auth(tokens["operator"])
        )
        assert ply.status_code == 200 and ply.content.startswith(b"ply"), ply.text[:300]
        assert any(p.endswith(".ply") for p in store.files("artefacts"))

        # An object gone from the bucket: 404 naming it, as a file gone from disk.
        store.remove(f"scans/{sha[:2]}/{sha}.pcd")
        gone = http.get(f"/api/v1/scans/{ref.json()['id']}/file", headers=auth(tokens["operator"]))
        assert gone.status_code == 404, gone.text
        assert (
            gone.json()["detail"]
            == f"the file of scan {ref.json()['id']} is missing from the store"
        )


def test_a_mover_stream_is_journalled_locally_and_its_segment_stored_in_the_bucket(
    deployment: S3Deployment, capsys: pytest.CaptureFixture[str]
) -> None:
    from apps.mover import main_mover

    d, tokens = deployment, deployment.tokens
    store = d.stack.storage()
    with d.http() as http:
        tube = http.post("/api/v1/tubes", headers=auth(tokens["admin"]), json={"name": "stream"})
        http.post(
            f"/api/v1/tubes/{tube.json()['id']}/segments",
            headers=auth(tokens["admin"]),
            json={"name": "S1", "chainage_start_m": 0.0, "chainage_end_m": 3.0},
        ).raise_for_status()
        argv = ["--server", d.base, "--token", tokens["mover"], "--simulate", "--length", "3"]
        argv += ["--mover-speed", "1.5", "--json", "--tube", str(tube.json()["id"])]
        assert main_mover(argv) == 0
        report = json.loads(capsys.readouterr().out)
        assert report["server"]["segments_done"] == 1, report
        run_id = report["run_id"]
        run = http.get(f"/api/v1/runs/{run_id}", headers=auth(tokens["operator"])).json()
        (segment,) = [s for s in run["segments"] if s.get("stored")]
        scan = http.get(f"/api/v1/scans/{segment['scan_id']}", headers=auth(tokens["operator"]))
        sha = scan.json()["sha256"]
        assert f"scans/{sha[:2]}/{sha}.pcd" in store.files("scans")
        # The journal is in the API's spool (an object store cannot append), not in the bucket.
        assert (d.stack.data_dir / "runs" / run_id / "journal.bin").stat().st_size > 0
        assert not any("journal" in key for key in store.files("runs"))
        mcap = http.get(f"/api/v1/runs/{run_id}/export.mcap", headers=auth(tokens["operator"]))
        assert mcap.status_code == 200 and len(mcap.content) > 1000
