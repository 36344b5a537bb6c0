"""Mover records and the geometry an upload stores: given by a mover, else the file's VIEWPOINT,
else nothing. Against both stacks (SQLite and PostgreSQL), no worker."""

from __future__ import annotations

import uuid
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from tests.backend.scenes import tube_scan
from tests.backend.stack import Stack, auth, cloud_bytes, make_segment, upload
from tubewatch.scan.types import PointCloud

SENSOR = {"axis_yz_m": [0.1, 0.9], "fov_deg": 270.0, "rotation_hz": 40.0}


def _create(client: TestClient, token: str, sensor: Any = None, **fields: Any) -> Any:
    body = {"name": f"mover-{uuid.uuid4().hex[:8]}", "sensor": SENSOR if sensor is None else sensor}
    return client.post("/api/v1/movers", headers=auth(token), json={**body, **fields})


def test_an_admin_records_a_mover_and_operators_read_it(
    client: TestClient, tokens: dict[str, str]
) -> None:
    admin, op = tokens["admin"], tokens["operator"]
    r = _create(client, admin, {**SENSOR, "pulse_rate_hz": 75_000.0, "range_sigma_m": 0.01})
    assert r.status_code == 201, r.text
    mover = r.json()
    assert isinstance(mover["id"], int)
    assert mover["sensor"]["axis_yz_m"] == [0.1, 0.9] and mover["sensor"]["fov_deg"] == 270.0
    assert mover["sensor"]["pulse_rate_hz"] == 75_000.0
    got = client.get(f"/api/v1/movers/{mover['id']}", headers=auth(op))
    assert got.status_code == 200 and got.json() == mover
    listed = client.get("/api/v1/movers?limit=1000", headers=auth(op)).json()
    assert listed["count"] == len(listed["data"]) >= 1
    assert mover["id"] in [m["id"] for m in listed["data"]]

    changed = client.patch(
        f"/api/v1/movers/{mover['id']}",
        headers=auth(admin),
        json={"sensor": {"axis_yz_m": [0.0, 1.4], "fov_deg": 360, "rotation_hz": 20}},
    )
    assert changed.status_code == 200, changed.text
    assert changed.json()["sensor"]["axis_yz_m"] == [0.0, 1.4]
    assert changed.json()["sensor"]["pulse_rate_hz"] is None, "the sensor is replaced whole"
    assert changed.json()["name"] == mover["name"]
    assert changed.json()["updated_at"] > mover["updated_at"]


def test_a_mount_matrix_gives_the_axis(client: TestClient, tokens: dict[str, str]) -> None:
    T = [[1, 0, 0, 0.2], [0, -1, 0, -0.3], [0, 0, -1, 1.1], [0, 0, 0, 1]]
    r = _create(client, tokens["admin"], {"T_body_sensor": T, "fov_deg": 180, "rotation_hz": 20})
    assert r.status_code == 201, r.text
    assert r.json()["sensor"]["axis_yz_m"] == pytest.approx([-0.3, 1.1])


def test_roles_names_and_missing_movers(client: TestClient, tokens: dict[str, str]) -> None:
    assert client.post("/api/v1/movers", json={"name": "x", "sensor": SENSOR}).status_code == 401
    for role in ("mover", "operator"):
        r = _create(client, tokens[role])
        assert r.status_code == 403 and "admin" in r.json()["detail"], r.text
    mover = _create(client, tokens["admin"]).json()
    r = client.patch(
        f"/api/v1/movers/{mover['id']}", headers=auth(tokens["operator"]), json={"name": "y"}
    )
    assert r.status_code == 403
    twin = _create(client, tokens["admin"], name=mover["name"])
    assert twin.status_code == 409 and mover["name"] in twin.json()["detail"]
    missing = client.get("/api/v1/movers/999999", headers=auth(tokens["operator"]))
    assert missing.status_code == 404 and missing.json()["detail"] == "mover 999999 does not exist"
    r = client.patch("/api/v1/movers/999999", headers=auth(tokens["admin"]), json={"name": "z"})
    assert r.status_code == 404


@pytest.mark.parametrize(
    ("sensor", "problem"),
    [
        ({"fov_deg": 180, "rotation_hz": 20}, "needs axis_yz_m (or T_body_sensor)"),
        ({**SENSOR, "axis_yz_m": [0.0, 900.0]}, "metres are expected"),
        ({**SENSOR, "axis_yz_m": [0.0]}, "axis_yz_m"),
        ({**SENSOR, "fov_deg": 400}, "fov_deg"),
        ({**SENSOR, "rotation_hz": 0}, "rotation_hz"),
        ({**SENSOR, "range_noise": 0.01}, "range_noise"),
        (
            {**SENSOR, "T_body_sensor": [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]},
            "rotation is not proper",
        ),
        (
            {
                **SENSOR,
                "T_body_sensor": [[1, 0, 0, 0], [0, 1, 0, 0.5], [0, 0, 1, 0.9], [0, 0, 0, 1]],
            },
            "disagrees with T_body_sensor",
        ),
    ],
)
def test_a_wrong_sensor_is_refused_naming_the_problem(
    client: TestClient, tokens: dict[str, str], sensor: dict[str, Any], problem: str
) -> None:
    r = _create(client, tokens["admin"], sensor)
    assert r.status_code == 422, r.text
    assert problem in r.text, r.json()


def _scans(client: TestClient, token: str, segment_id: int) -> int:
    listing = client.get(f"/api/v1/segments/{segment_id}/scans", headers=auth(token)).json()
    return int(listing["count"])


def test_an_upload_with_a_mover_stores_its_geometry(
    stack: Stack, client: TestClient, tokens: dict[str, str]
) -> None:
    mover = _create(client, tokens["admin"]).json()
    seg = make_segment(client, tokens["admin"])
    scan = cloud_bytes(tube_scan(seed=11, length_m=1.0))
    r = upload(client, tokens["mover"], seg["id"], scan, extra={"mover_id": str(mover["id"])})
    assert r.status_code == 201, r.text
    stored = r.json()
    assert stored["mover_id"] == mover["id"]
    geometry = stored["geometry"]
    assert geometry["source"] == "given" and geometry["axis_yz_m"] == [0.1, 0.9]
    assert geometry["fov_deg"] == 270.0 and geometry["rotation_hz"] == 40.0
    assert geometry["axis_sigma_m"] == 0.0
    read = client.get(f"/api/v1/scans/{stored['id']}", headers=auth(tokens["operator"])).json()
    assert read["geometry"] == geometry

    # A later change of the mover leaves the stored scan as it was.
    client.patch(
        f"/api/v1/movers/{mover['id']}",
        headers=auth(tokens["admin"]),
        json={"sensor": {"axis_yz_m": [0.0, 2.0]}},
    )
    again = client.get(f"/api/v1/scans/{stored['id']}", headers=auth(tokens["operator"])).json()
    assert again["geometry"] == geometry


@pytest.mark.parametrize("mover_id", ["999999", "seven", "-1"])
def test_an_upload_naming_no_mover_is_refused_and_stores_nothing(
    stack: Stack, client: TestClient, tokens: dict[str, str], mover_id: str
) -> None:
    seg = make_segment(client, tokens["admin"])
    files_before = stack.storage().files("scans")
    scan = cloud_bytes(tube_scan(seed=12, length_m=1.0))
    r = upload(client, tokens["mover"], seg["id"], scan, extra={"mover_id": mover_id})
    assert r.status_code == 422, r.text
    assert f"mover_id {mover_id!r}" in r.json()["detail"] or f"mover_id {mover_id}:" in r.text
    assert _scans(client, tokens["operator"], seg["id"]) == 0
    assert stack.storage().files("scans") == files_before


def test_without_a_mover_the_files_viewpoint_or_nothing(
    client: TestClient, tokens: dict[str, str]
) -> None:
    seg = make_segment(client, tokens["admin"])
    cloud = tube_scan(seed=13, length_m=1.0, offset_m=(0.0, 0.05, -0.02))
    r = upload(client, tokens["mover"], seg["id"], cloud_bytes(cloud), kind="reference")
    assert r.status_code == 201, r.text
    geometry = r.json()["geometry"]
    assert geometry["source"] == "viewpoint", geometry
    assert geometry["axis_yz_m"] == pytest.approx([0.05, 1.18], abs=1e-6)
    assert r.json()["mover_id"] is None

    # A PCD whose VIEWPOINT is PCL's identity says nothing: the core estimates the axis.
    silent = PointCloud(cloud.points, viewpoint=np.array([0.0, 0, 0, 1, 0, 0, 0]))
    r = upload(client, tokens["mover"], seg["id"], cloud_bytes(silent), kind="comparison")
    assert r.status_code == 201, r.text
    assert r.json()["geometry"] is None
