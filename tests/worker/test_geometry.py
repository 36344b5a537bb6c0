"""Each scan's scanner geometry reaches the comparison: the result stores each scan's geometry
and what the core used. No anomaly counts here (detection is not what this tests)."""

from __future__ import annotations

import uuid

import pytest
from fastapi.testclient import TestClient

from tests.backend.scenes import tube_scan
from tests.backend.stack import (
    WorkerProcess,
    auth,
    cloud_bytes,
    make_segment,
    upload,
    wait_for_comparison,
)

REFERENCE = cloud_bytes(tube_scan(seed=21))
COMPARISON = cloud_bytes(tube_scan(seed=22, offset_m=(0.01, 0.0, 0.0)))


def _mover(client: TestClient, admin: str, axis_yz_m: list[float], rotation_hz: float) -> int:
    r = client.post(
        "/api/v1/movers",
        headers=auth(admin),
        json={
            "name": f"mover-{uuid.uuid4().hex[:8]}",
            "sensor": {"axis_yz_m": axis_yz_m, "fov_deg": 360, "rotation_hz": rotation_hz},
        },
    )
    assert r.status_code == 201, r.text
    return int(r.json()["id"])


def test_scans_of_two_movers_are_compared_each_with_its_own_geometry(
    client: TestClient, tokens: dict[str, str], worker: WorkerProcess
) -> None:
    admin, mover, op = tokens["admin"], tokens["mover"], tokens["operator"]
    first = _mover(client, admin, [0.0, 1.2], 20.0)
    second = _mover(client, admin, [0.01, 1.19], 40.0)
    seg = make_segment(client, admin)
    ref = upload(client, mover, seg["id"], REFERENCE, extra={"mover_id": str(first)})
    assert ref.status_code == 201, ref.text
    cmp = upload(
        client, mover, seg["id"], COMPARISON, kind="comparison", extra={"mover_id": str(second)}
    )
    assert cmp.status_code == 201 and cmp.json()["comparison_queued"], cmp.text
    job = wait_for_comparison(client, op, cmp.json()["comparison"]["id"], worker=worker)
    assert job["status"] == "done", job["error"]

    stored, used = job["geometry"]["stored"], job["geometry"]["used"]
    assert stored["reference"] == ref.json()["geometry"]
    assert stored["comparison"] == cmp.json()["geometry"]
    assert stored["reference"]["axis_yz_m"] == [0.0, 1.2]
    assert stored["reference"]["rotation_hz"] == 20.0
    assert stored["comparison"]["axis_yz_m"] == [0.01, 1.19]
    assert stored["comparison"]["rotation_hz"] == 40.0
    # The core used exactly what each mover states, for each scan its own.
    assert used == stored
    assert used["reference"]["source"] == used["comparison"]["source"] == "given"
    listed = client.get(f"/api/v1/segments/{seg['id']}/comparisons", headers=auth(op)).json()
    assert listed["data"][0]["geometry"] == job["geometry"]


def test_without_movers_the_core_is_left_the_files_viewpoints(
    client: TestClient, tokens: dict[str, str], worker: WorkerProcess
) -> None:
    admin, mover, op = tokens["admin"], tokens["mover"], tokens["operator"]
    seg = make_segment(client, admin, start=200.0, end=260.0)
    ref = upload(client, mover, seg["id"], REFERENCE)
    cmp = upload(client, mover, seg["id"], COMPARISON, kind="comparison")
    assert ref.status_code == cmp.status_code == 201, (ref.text, cmp.text)
    assert ref.json()["geometry"]["source"] == cmp.json()["geometry"]["source"] == "viewpoint"
    job = wait_for_comparison(client, op, cmp.json()["comparison"]["id"], worker=worker)
    assert job["status"] == "done", job["error"]
    # The worker hands the core no geometry here: it reads each file's VIEWPOINT itself.
    stored, used = job["geometry"]["stored"], job["geometry"]["used"]
    assert stored["reference"] == ref.json()["geometry"]
    assert stored["comparison"] == cmp.json()["geometry"]
    for which in ("reference", "comparison"):
        assert used[which]["source"] == "viewpoint", used
        assert used[which]["axis_yz_m"] == pytest.approx(stored[which]["axis_yz_m"])
