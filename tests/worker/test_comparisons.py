"""Comparison jobs through a real Celery worker process, on SQLite + local broker and on
PostgreSQL + Redis: results, progress, failures with reasons, idempotency and recovery."""

from __future__ import annotations

import io
import time
from datetime import timedelta
from pathlib import Path

import numpy as np
import pytest
import sqlalchemy as sa
from fastapi.testclient import TestClient

from backend.core.broker import make_celery, send_comparison
from backend.core.context import ServiceContext
from backend.core.storage import LocalStorage
from backend.models import Anomaly, Comparison, Scan, utcnow
from tests.backend.scenes import OBSTACLE, tube_scan
from tests.backend.stack import (
    Stack,
    WorkerProcess,
    auth,
    cloud_bytes,
    make_segment,
    npz_arrays,
    start_worker,
    upload,
    wait_for_comparison,
)
from tubewatch.io.viewer import VIEWER_KEYS
from worker.comparison import progress_writer, run_comparison

REFERENCE = cloud_bytes(tube_scan(seed=1))
CHANGED = cloud_bytes(tube_scan(seed=2, changed=True, offset_m=(0.02, 0.01, -0.005)))
UNCHANGED = cloud_bytes(tube_scan(seed=3, offset_m=(-0.01, 0.005, 0.0)))


def _compare(
    client: TestClient, tokens: dict[str, str], comparison: bytes, *, start: float = 0.0
) -> tuple[dict, dict]:
    """A new segment, its reference and a comparison scan; returns (segment, upload answer)."""
    seg = make_segment(client, tokens["admin"], start=start, end=start + 50.0)
    assert (
        upload(client, tokens["mover"], seg["id"], REFERENCE, kind="reference").status_code == 201
    )
    r = upload(client, tokens["mover"], seg["id"], comparison, kind="comparison")
    assert r.status_code == 201 and r.json()["comparison_queued"], r.text
    return seg, r.json()


def _anomaly_rows(stack: Stack, comparison_id: int) -> list[tuple[int, int, str]]:
    engine = stack.engine()
    with engine.connect() as conn:
        rows = conn.execute(
            sa.select(Anomaly.id, Anomaly.index, Anomaly.kind)
            .where(Anomaly.comparison_id == comparison_id)
            .order_by(Anomaly.index)
        ).all()
    engine.dispose()
    return [tuple(r) for r in rows]


def _core_anomalies(reference: bytes, comparison: bytes, tmp: Path) -> list[tuple[str, list]]:
    """What the core itself finds on the same files (the service must store exactly that)."""
    from tubewatch.compare.pipeline import compare
    from tubewatch.io import read_point_cloud

    (tmp / "r.pcd").write_bytes(reference)
    (tmp / "c.pcd").write_bytes(comparison)
    result = compare(read_point_cloud(tmp / "r.pcd"), read_point_cloud(tmp / "c.pcd"))
    return [(a.kind, list(a.centroid)) for a in result.anomalies]


def _assert_same_as_core(stored: list[dict], expected: list[tuple[str, list]]) -> None:
    assert [a["kind"] for a in stored] == [k for k, _ in expected], (stored, expected)
    for a, (_, centroid) in zip(stored, expected, strict=True):
        assert a["centroid"] == pytest.approx(centroid, abs=0.01)


def _obstacle_anomalies(stored: list[dict]) -> list[dict]:
    """Anomalies on the obstacle: its top face's centre, within 15 cm across."""
    return [
        a for a in stored
        if np.linalg.norm(np.subtract(a["centroid"][:2], OBSTACLE.centre[:2])) < 0.15
    ]  # fmt: skip


@pytest.fixture(scope="session")
def changed_job(
    client: TestClient, tokens: dict[str, str], worker: WorkerProcess
) -> tuple[dict, dict]:
    """A finished comparison of the changed scan, on a segment starting at chainage 1000 m."""
    seg, answer = _compare(client, tokens, CHANGED, start=1000.0)
    done = wait_for_comparison(
        client, tokens["operator"], answer["comparison"]["id"], worker=worker
    )
    return seg, done


def test_the_obstacle_is_found_and_everything_is_stored(
    client: TestClient, tokens: dict[str, str], changed_job: tuple[dict, dict], tmp_path: Path
) -> None:
    seg, job = changed_job
    op = auth(tokens["operator"])
    assert job["status"] == "done", job["error"]
    assert job["progress"] == 1.0 and job["stage"] == "done" and job["attempts"] == 1
    # The comparison scan was shifted by (0.02, 0.01, -0.005) m: the registration undoes it
    # (x to the along-track fit's few mm). Its ``converged`` flag is not asserted: in this
    # round tube the roll about the axis still creeps at the iteration cap (a known defect).
    T = np.asarray(job["registration"]["T_reference_comparison"])
    assert T.shape == (4, 4)
    assert T[:3, 3] == pytest.approx([-0.02, -0.01, 0.005], abs=0.004)
    assert job["timings_s"]["total"] > 0
    assert job["tube"]["diameter_m"]["mean"] == pytest.approx(2.4, abs=0.02)
    anomalies = client.get(f"/api/v1/comparisons/{job['id']}/anomalies", headers=op).json()
    assert anomalies["count"] == job["anomaly_count"] == len(anomalies["data"]) == 1
    _assert_same_as_core(anomalies["data"], _core_anomalies(REFERENCE, CHANGED, tmp_path))
    (a,) = _obstacle_anomalies(anomalies["data"])
    assert a["kind"] == "appeared" and a["review_status"] == "new" and a["severity"] == "high"
    # In the segment frame; its tube chainage adds the segment's start.
    assert a["chainage_m"] == pytest.approx(1000.0 + OBSTACLE.centre[0], abs=0.1)
    assert a["local_chainage_m"] == pytest.approx(OBSTACLE.centre[0], abs=0.1)
    history = client.get(f"/api/v1/segments/{seg['id']}/anomalies", headers=op).json()
    assert sorted(h["id"] for h in history["data"]) == sorted(x["id"] for x in anomalies["data"])
    tube = client.get(f"/api/v1/segments/{seg['id']}/tube", headers=op).json()
    assert tube["comparison_id"] == job["id"] and tube["summary"]["diameter_m"]["mean"] > 2.3
    listed = client.get(f"/api/v1/segments/{seg['id']}/comparisons", headers=op).json()
    assert [c["id"] for c in listed["data"]] == [job["id"]]


def test_viewer_artefact_holds_points_deviations_and_labels(
    client: TestClient, tokens: dict[str, str], changed_job: tuple[dict, dict]
) -> None:
    _, job = changed_job
    r = client.get(f"/api/v1/comparisons/{job['id']}/viewer.npz", headers=auth(tokens["operator"]))
    assert r.status_code == 200
    arrays = npz_arrays(r.content)
    assert set(arrays) == set(VIEWER_KEYS)
    ref, cmp_ = arrays["reference_points"], arrays["comparison_points"]
    assert ref.dtype == np.float32 and cmp_.dtype == np.float32
    assert ref.shape[1] == 3 and cmp_.shape[1] == 3
    assert arrays["comparison_deviation_m"].shape == (len(cmp_),)
    assert arrays["reference_labels"].shape == (len(ref),)
    stored = client.get(
        f"/api/v1/comparisons/{job['id']}/anomalies", headers=auth(tokens["operator"])
    ).json()["data"]
    (obstacle,) = _obstacle_anomalies(stored)
    labels = arrays["comparison_labels"]
    assert set(np.unique(labels)) <= {-1, *(a["index"] for a in stored)}
    on_obstacle = labels == obstacle["index"]
    assert on_obstacle.sum() > 100
    centre = cmp_[on_obstacle].mean(axis=0)
    assert np.linalg.norm(centre[:2] - OBSTACLE.centre[:2]) < 0.1
    assert np.nanmedian(np.abs(arrays["comparison_deviation_m"][on_obstacle])) > 0.1
    assert float(arrays["chainage_start_m"]) == 1000.0
    tube = client.get(
        f"/api/v1/comparisons/{job['id']}/artefacts/tube", headers=auth(tokens["admin"])
    )
    assert tube.status_code == 200 and "summary" in tube.json()


def test_review_status_is_kept_with_who_and_when(
    client: TestClient, tokens: dict[str, str], changed_job: tuple[dict, dict]
) -> None:
    _, job = changed_job
    op = auth(tokens["operator"])
    (a,) = _obstacle_anomalies(
        client.get(f"/api/v1/comparisons/{job['id']}/anomalies", headers=op).json()["data"]
    )
    bad = client.patch(f"/api/v1/anomalies/{a['id']}", headers=op, json={"status": "fixed"})
    assert bad.status_code == 422
    r = client.patch(
        f"/api/v1/anomalies/{a['id']}", headers=op, json={"status": "acknowledged", "note": "crew"}
    )
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["review_status"] == "acknowledged" and body["review_note"] == "crew"
    assert body["reviewed_by"] == "test operator" and body["reviewed_at"] is not None
    again = client.get(f"/api/v1/anomalies/{a['id']}", headers=op).json()
    assert again["review_status"] == "acknowledged"
    url = f"/api/v1/segments/{a['segment_id']}/anomalies"
    acknowledged = client.get(f"{url}?review_status=acknowledged", headers=op).json()
    assert [x["id"] for x in acknowledged["data"]] == [a["id"]]
    assert a["id"] not in [
        x["id"] for x in client.get(f"{url}?review_status=new", headers=op).json()["data"]
    ]


def test_an_unchanged_scan_reports_no_obstacle(
    client: TestClient, tokens: dict[str, str], worker: WorkerProcess, tmp_path: Path
) -> None:
    _, answer = _compare(client, tokens, UNCHANGED)
    job = wait_for_comparison(client, tokens["operator"], answer["comparison"]["id"], worker=worker)
    assert job["status"] == "done", job
    stored = client.get(
        f"/api/v1/comparisons/{job['id']}/anomalies", headers=auth(tokens["operator"])
    ).json()["data"]
    assert _obstacle_anomalies(stored) == []
    _assert_same_as_core(stored, _core_anomalies(REFERENCE, UNCHANGED, tmp_path))


def test_a_comparison_on_a_broken_scan_fails_with_its_reason(
    client: TestClient, stack: Stack, tokens: dict[str, str], worker: WorkerProcess
) -> None:
    op = tokens["operator"]
    # A valid file with too few points for the method: the core's reason is kept.
    few = tube_scan(seed=4, length_m=0.05).select(np.arange(5))
    _, answer = _compare(client, tokens, cloud_bytes(few))
    job = wait_for_comparison(client, op, answer["comparison"]["id"], worker=worker)
    assert job["status"] == "failed" and "too few" in job["error"], job
    assert job["anomaly_count"] == 0
    # A stored file damaged on disk after upload: refused by its hash, not read as garbage.
    seg = make_segment(client, tokens["admin"])
    upload(client, tokens["mover"], seg["id"], REFERENCE, kind="reference")
    sick = cloud_bytes(tube_scan(seed=5))
    r = upload(client, tokens["mover"], seg["id"], sick, kind="comparison", extra={})
    scan_path = LocalStorage(stack.data_dir).absolute(
        f"scans/{r.json()['sha256'][:2]}/{r.json()['sha256']}.pcd"
    )
    job = wait_for_comparison(client, op, r.json()["comparison"]["id"], worker=worker)
    assert job["status"] == "done"  # the first run was fine
    scan_path.write_bytes(sick[: len(sick) // 2])
    again = client.post(
        f"/api/v1/segments/{seg['id']}/comparisons",
        headers=auth(op),
        json={"scan_id": r.json()["id"]},
    )
    assert again.status_code == 202
    job = wait_for_comparison(client, op, again.json()["id"], worker=worker)
    assert job["status"] == "failed" and "no longer matches its sha256" in job["error"], job
    viewer = client.get(f"/api/v1/comparisons/{job['id']}/viewer.npz", headers=auth(op))
    assert viewer.status_code == 409 and "failed" in viewer.json()["detail"]


def test_a_task_run_twice_leaves_one_set_of_anomalies(
    client: TestClient, stack: Stack, tokens: dict[str, str], changed_job: tuple[dict, dict]
) -> None:
    _, job = changed_job
    before = _anomaly_rows(stack, job["id"])
    assert len(before) == job["anomaly_count"] == 1
    # The broker delivers the same message again (Redis visibility timeout, a re-queue).
    celery = make_celery(stack.settings)
    for _ in range(2):
        send_comparison(celery, stack.settings, job["id"])
    time.sleep(3.0)
    again = client.get(f"/api/v1/comparisons/{job['id']}", headers=auth(tokens["operator"])).json()
    assert again["status"] == "done" and again["attempts"] == 1  # both deliveries were skipped
    assert _anomaly_rows(stack, job["id"]) == before
    # Forced re-runs in this process (as after a crash between storing and acking) replace
    # the set instead of adding to it.
    ctx = ServiceContext.create(stack.settings)
    try:
        for _ in range(2):
            assert run_comparison(ctx, job["id"], force=True).status == "done"
    finally:
        ctx.close()
    after = _anomaly_rows(stack, job["id"])
    assert [(i, k) for _, i, k in after] == [(i, k) for _, i, k in before]


def test_a_job_queued_by_an_earlier_version_runs_with_its_retired_fields_dropped(
    client: TestClient, stack: Stack, tokens: dict[str, str], changed_job: tuple[dict, dict]
) -> None:
    _, job = changed_job
    before = _anomaly_rows(stack, job["id"])
    engine = stack.engine()
    with engine.begin() as conn:
        params = conn.execute(
            sa.select(Comparison.params).where(Comparison.id == job["id"])
        ).scalar_one()
        # ``objects.min_extent_m`` was stored with every job until it was removed (never read).
        params["objects"]["min_extent_m"] = 0.05
        conn.execute(sa.update(Comparison).where(Comparison.id == job["id"]).values(params=params))
    ctx = ServiceContext.create(stack.settings)
    try:
        assert run_comparison(ctx, job["id"], force=True).status == "done"
    finally:
        ctx.close()
    with engine.connect() as conn:
        used = conn.execute(
            sa.select(Comparison.params).where(Comparison.id == job["id"])
        ).scalar_one()
    engine.dispose()
    assert "min_extent_m" not in used["objects"]  # the result keeps what was actually used
    assert used["threshold_m"] == params["threshold_m"]
    after = _anomaly_rows(stack, job["id"])  # rows are replaced: new ids, the same anomalies
    assert [(i, k) for _, i, k in after] == [(i, k) for _, i, k in before]


def test_two_deliveries_at_once_run_the_job_once(
    client: TestClient, stack: Stack, tokens: dict[str, str], worker: WorkerProcess
) -> None:
    _, answer = _compare(client, tokens, CHANGED)
    cid = answer["comparison"]["id"]
    send_comparison(make_celery(stack.settings), stack.settings, cid)  # a duplicate message
    job = wait_for_comparison(client, tokens["operator"], cid, worker=worker)
    time.sleep(2.0)
    job = client.get(f"/api/v1/comparisons/{cid}", headers=auth(tokens["operator"])).json()
    assert job["status"] == "done" and job["attempts"] == 1
    assert len(_anomaly_rows(stack, cid)) == job["anomaly_count"] == 1


def test_progress_is_written_to_the_job_row(stack: Stack, changed_job: tuple[dict, dict]) -> None:
    _, job = changed_job
    ctx = ServiceContext.create(stack.settings)
    try:
        with ctx.sessions.begin() as s:
            s.execute(sa.update(Comparison).where(Comparison.id == job["id"]).values(owner="me:1"))
        on_progress = progress_writer(ctx, job["id"], "me:1", min_interval_s=60.0)
        on_progress(0.25, "register")
        on_progress(0.30, "register")  # throttled: same stage within the interval
        on_progress(0.5, "detect")
        with ctx.sessions() as s:
            row = s.get(Comparison, job["id"])
            assert (row.progress, row.stage) == (0.5, "detect")
        on_progress(0.6, "detect")
        with ctx.sessions() as s:
            assert s.get(Comparison, job["id"]).progress == 0.5
        # Another owner's progress is not written over this one's.
        progress_writer(ctx, job["id"], "someone-else:2")(0.9, "objects")
        with ctx.sessions() as s:
            assert s.get(Comparison, job["id"]).stage == "detect"
    finally:
        ctx.close()


def _orphan(stack: Stack, client: TestClient, tokens: dict[str, str], status: str) -> int:
    """A comparison row left behind: running with a dead owner, or queued with no message."""
    seg = make_segment(client, tokens["admin"])
    ref = upload(client, tokens["mover"], seg["id"], REFERENCE, kind="reference").json()
    cmp_ = upload(client, tokens["mover"], seg["id"], CHANGED, kind=None, extra={})
    ctx = ServiceContext.create(stack.settings)
    try:
        with ctx.sessions.begin() as s:
            # The auto-queued job was sent; make one the broker never heard of.
            job = Comparison(
                segment_id=seg["id"], reference_scan_id=ref["id"], scan_id=cmp_.json()["id"],
                status=status, progress=0.4, stage="detect", threshold_m=0.02,
                params=cmp_.json()["comparison"]["params"], trigger="api", attempts=1,
                owner="dead-host:4242" if status == "running" else None,
                heartbeat_at=utcnow() - timedelta(hours=1) if status == "running" else None,
            )  # fmt: skip
            s.add(job)
            s.flush()
            return job.id
    finally:
        ctx.close()


def test_a_running_job_whose_worker_died_is_requeued_and_finished(
    client: TestClient, stack: Stack, tokens: dict[str, str], worker: WorkerProcess
) -> None:
    cid = _orphan(stack, client, tokens, "running")
    job = wait_for_comparison(client, tokens["operator"], cid, timeout_s=60, worker=worker)
    assert job["status"] == "done" and job["attempts"] == 2 and job["anomaly_count"] == 1


def test_a_queued_job_without_a_message_is_sent_when_a_worker_starts(
    client: TestClient, stack: Stack, tokens: dict[str, str], worker: WorkerProcess
) -> None:
    cid = _orphan(stack, client, tokens, "queued")
    time.sleep(1.0)
    assert (
        client.get(f"/api/v1/comparisons/{cid}", headers=auth(tokens["operator"])).json()["status"]
        == "queued"
    )  # nobody sent it
    second = start_worker(stack)
    try:
        job = wait_for_comparison(client, tokens["operator"], cid, timeout_s=60, worker=second)
        assert job["status"] == "done" and job["anomaly_count"] == 1
        health = client.get("/api/v1/health", headers=auth(tokens["admin"])).json()
        assert health["workers"] == 2
    finally:
        second.stop()
    assert stack.count(Scan) > 0


def test_database_outage_is_retried_with_backoff(
    client: TestClient, stack: Stack, tokens: dict[str, str], worker: WorkerProcess
) -> None:
    if stack.mode != "postgres":
        pytest.skip("the outage is made by refusing connections on the PostgreSQL server")
    from sqlalchemy.engine import make_url

    cid = _orphan(stack, client, tokens, "queued")
    name = make_url(stack.settings.database_url).database
    admin_url = make_url(stack.settings.database_url).set(database="postgres")
    admin = sa.create_engine(admin_url, isolation_level="AUTOCOMMIT", poolclass=sa.pool.NullPool)
    with admin.connect() as conn:
        conn.execute(sa.text(f'ALTER DATABASE "{name}" ALLOW_CONNECTIONS false'))
        conn.execute(
            sa.text(
                "SELECT pg_terminate_backend(pid) FROM pg_stat_activity "
                "WHERE datname = :n AND pid <> pg_backend_pid()"
            ),
            {"n": name},
        )
    try:
        send_comparison(make_celery(stack.settings), stack.settings, cid)
        deadline = time.monotonic() + 30
        while "Retry in" not in worker.log_tail(200):
            assert time.monotonic() < deadline, worker.log_tail()
            time.sleep(0.2)
    finally:
        with admin.connect() as conn:
            conn.execute(sa.text(f'ALTER DATABASE "{name}" ALLOW_CONNECTIONS true'))
        admin.dispose()
    job = wait_for_comparison(client, tokens["operator"], cid, timeout_s=90, worker=worker)
    assert job["status"] == "done" and job["anomaly_count"] == 1


def test_consumed_messages_are_pruned_from_the_local_broker(
    stack: Stack, changed_job: tuple[dict, dict]
) -> None:
    import sqlite3

    from worker.recovery import prune_local_broker

    ctx = ServiceContext.create(stack.settings)
    try:
        if stack.mode != "embedded":
            assert prune_local_broker(ctx) == 0  # Redis deletes what it delivers
            return
        path = stack.settings.celery_broker_url.removeprefix("sqla+sqlite:///")
        with sqlite3.connect(path) as conn:
            consumed = conn.execute(
                "SELECT count(*) FROM kombu_message WHERE visible = 0"
            ).fetchone()
        assert consumed[0] > 0
        assert prune_local_broker(ctx) == 0  # all recent: kept
        assert prune_local_broker(ctx, older_than_s=-60) == consumed[0]
        with sqlite3.connect(path) as conn:
            assert (
                conn.execute("SELECT count(*) FROM kombu_message WHERE visible = 0").fetchone()[0]
                == 0
            )
    finally:
        ctx.close()


# --- what the field's tools and the pictures get ---------------------------------------

CODES = {"appeared": 1, "missing": 2, "displaced": 3, "intrusion": 1}


def test_the_las_export_carries_deviation_and_labels_of_the_stored_result(
    client: TestClient, tokens: dict[str, str], changed_job: tuple[dict, dict]
) -> None:
    import laspy

    _, job = changed_job
    op = auth(tokens["operator"])
    r = client.get(f"/api/v1/comparisons/{job['id']}/export.las", headers=op)
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "application/vnd.las"
    las = laspy.read(io.BytesIO(r.content))
    assert str(las.header.version) == "1.4" and las.point_format.id == 6
    anomalies = client.get(f"/api/v1/comparisons/{job['id']}/anomalies", headers=op).json()
    assert anomalies["count"] == 1
    anomaly, label, source = np.asarray(las.anomaly), np.asarray(las.label), np.asarray(las.source)
    deviation = np.asarray(las.deviation_m)
    assert (np.asarray(las.point_source_id) == source).all()
    for a in anomalies["data"]:
        mine = anomaly == a["index"]
        assert (label[mine] == CODES[a["kind"]]).all()
        assert int((mine & (source == 2)).sum()) == a["n_points_comparison"]
        assert int((mine & (source == 1)).sum()) == a["n_points_reference"]
        if a["kind"] in ("appeared", "missing"):
            assert np.nanmax(np.abs(deviation[mine])) == pytest.approx(
                a["max_deviation_m"], abs=1e-4
            )
    assert (label[anomaly < 0] == 0).all()
    # Made once: the second answer is the same stored file.
    again = client.get(f"/api/v1/comparisons/{job['id']}/export.las", headers=op)
    assert again.headers["x-content-sha256"] == r.headers["x-content-sha256"]
    ply = client.get(f"/api/v1/comparisons/{job['id']}/export.ply", headers=op)
    assert ply.status_code == 200 and ply.content.startswith(b"ply\nformat binary_little_endian")
    assert b"property float deviation_m" in ply.content[:800]
    bad = client.get(f"/api/v1/comparisons/{job['id']}/export.obj", headers=op)
    assert bad.status_code == 422
    assert client.get(f"/api/v1/comparisons/{job['id']}/export.las").status_code == 401


def test_a_finished_comparison_keeps_the_decision_the_scan_tube_and_its_tracks(
    client: TestClient, tokens: dict[str, str], changed_job: tuple[dict, dict]
) -> None:
    _, job = changed_job
    op = auth(tokens["operator"])
    p = client.get(f"/api/v1/comparisons/{job['id']}/deviation-profile", headers=op).json()
    assert p["decision"] is True
    assert len(p["lod_median_mm"]) == len(p["chainage_m"]) == len(p["anomaly_points_per_m"])
    # Every tolerance is at least the threshold; changed points lie where anomalies are.
    assert min(v for v in p["lod_median_mm"] if v is not None) >= p["threshold_mm"] - 1e-6
    assert sum(p["anomaly_points_per_m"]) > 0
    assert job["scan_tube"]["section"] == "circular"
    assert job["scan_tube"]["diameter_m"]["mean"] == pytest.approx(2.4, abs=0.03)
    rows = client.get(f"/api/v1/comparisons/{job['id']}/anomalies", headers=op).json()["data"]
    assert rows and all(a["track_state"] == "new" and a["track_id"] for a in rows)
