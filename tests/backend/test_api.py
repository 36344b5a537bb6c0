"""Tubes, segments, list endpoints, health and the OpenAPI document, on both databases."""

from __future__ import annotations

from fastapi.testclient import TestClient

from tests.backend.stack import Stack, auth, make_segment


def test_health_reports_database_migrations_and_mode_to_an_admin(
    client: TestClient, stack: Stack, tokens: dict[str, str]
) -> None:
    r = client.get("/api/v1/health", headers=auth(tokens["admin"]))
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["status"] == "ok"
    assert body["database"] == "ok" and body["migrations"] == "at head"
    assert body["mode"] == ("embedded" if stack.mode == "embedded" else "distributed")
    assert body["workers"] == 0  # none started for tests/backend
    if stack.mode == "postgres":
        assert body["broker"] == "ok (redis)"


def test_openapi_document_lists_the_contract(client: TestClient) -> None:
    spec = client.get("/openapi.json").json()
    paths = spec["paths"]
    for path, method in [
        ("/api/v1/tubes", "post"),
        ("/api/v1/tubes/{tube_id}/segments", "post"),
        ("/api/v1/segments/{segment_id}/scans", "post"),
        ("/api/v1/segments/{segment_id}/comparisons", "post"),
        ("/api/v1/comparisons/{comparison_id}", "get"),
        ("/api/v1/comparisons/{comparison_id}/anomalies", "get"),
        ("/api/v1/health", "get"),
        ("/api/v1/anomalies/{anomaly_id}", "patch"),
        ("/api/v1/segments/{segment_id}/anomalies", "get"),
        ("/api/v1/comparisons/{comparison_id}/viewer.npz", "get"),
    ]:
        assert method in paths[path], (path, method)
    upload = paths["/api/v1/segments/{segment_id}/scans"]["post"]["requestBody"]
    assert "file" in upload["content"]["multipart/form-data"]["schema"]["properties"]
    assert client.get("/docs").status_code == 200


def test_tube_and_segments_are_created_listed_and_read(
    client: TestClient, tokens: dict[str, str]
) -> None:
    admin, operator = tokens["admin"], tokens["operator"]
    tube = client.post("/api/v1/tubes", headers=auth(admin), json={"name": "Line A"})
    assert tube.status_code == 201, tube.text
    tube_id = tube.json()["id"]
    for name, start, end in [("S2", 100.0, 200.0), ("S1", 0.0, 100.0)]:
        r = client.post(
            f"/api/v1/tubes/{tube_id}/segments",
            headers=auth(admin),
            json={"name": name, "chainage_start_m": start, "chainage_end_m": end},
        )
        assert r.status_code == 201, r.text
        assert r.json()["length_m"] == 100.0 and r.json()["reference_scan_id"] is None
    listed = client.get(f"/api/v1/tubes/{tube_id}/segments", headers=auth(operator)).json()
    assert listed["count"] == 2
    assert [s["name"] for s in listed["data"]] == ["S1", "S2"]  # by chainage
    tubes = client.get("/api/v1/tubes", headers=auth(operator)).json()
    assert any(t["id"] == tube_id and t["segment_count"] == 2 for t in tubes["data"])
    assert tubes["count"] == len(tubes["data"])
    one = client.get(f"/api/v1/segments/{listed['data'][0]['id']}", headers=auth(operator))
    assert one.status_code == 200 and one.json()["tube_id"] == tube_id


def test_bad_tubes_and_segments_are_refused_with_reasons(
    client: TestClient, tokens: dict[str, str]
) -> None:
    admin = tokens["admin"]
    seg = make_segment(client, admin, start=500.0, end=600.0)
    tube_id = seg["tube_id"]
    tube_name = client.get(f"/api/v1/tubes/{tube_id}", headers=auth(admin)).json()["name"]
    dup = client.post("/api/v1/tubes", headers=auth(admin), json={"name": tube_name})
    assert dup.status_code == 409 and "exists already" in dup.json()["detail"]
    assert client.post("/api/v1/tubes", headers=auth(admin), json={"name": ""}).status_code == 422

    def add(body: dict) -> tuple[int, str]:
        r = client.post(f"/api/v1/tubes/{tube_id}/segments", headers=auth(admin), json=body)
        return r.status_code, r.text

    code, text = add({"name": "rev", "chainage_start_m": 10.0, "chainage_end_m": 5.0})
    assert code == 422 and "must be greater than" in text
    code, text = add({"name": "over", "chainage_start_m": 550.0, "chainage_end_m": 650.0})
    assert code == 409 and "overlaps segment" in text
    code, text = add({"name": "S01", "chainage_start_m": 700.0, "chainage_end_m": 800.0})
    assert code == 409 and "named 'S01'" in text
    code, _ = add({"name": "nan", "chainage_start_m": "nan", "chainage_end_m": 1.0})
    assert code == 422
    missing = client.post(
        "/api/v1/tubes/999999/segments",
        headers=auth(admin),
        json={"name": "x", "chainage_start_m": 0, "chainage_end_m": 1},
    )
    assert missing.status_code == 404 and "tube 999999 does not exist" in missing.json()["detail"]
    listed = client.get(f"/api/v1/tubes/{tube_id}/segments", headers=auth(admin)).json()
    assert listed["count"] == 1  # nothing of the refused ones was stored


def test_unknown_ids_are_404_everywhere(client: TestClient, tokens: dict[str, str]) -> None:
    op = auth(tokens["operator"])
    for path in [
        "/api/v1/tubes/424242",
        "/api/v1/segments/424242",
        "/api/v1/segments/424242/scans",
        "/api/v1/segments/424242/comparisons",
        "/api/v1/segments/424242/anomalies",
        "/api/v1/segments/424242/tube",
        "/api/v1/scans/424242",
        "/api/v1/comparisons/424242",
        "/api/v1/comparisons/424242/anomalies",
        "/api/v1/comparisons/424242/viewer.npz",
        "/api/v1/anomalies/424242",
    ]:
        r = client.get(path, headers=op)
        assert r.status_code == 404, (path, r.status_code, r.text)
        assert "424242" in r.json()["detail"]


def test_pagination_is_validated(client: TestClient, tokens: dict[str, str]) -> None:
    op = auth(tokens["operator"])
    assert client.get("/api/v1/tubes?limit=0", headers=op).status_code == 422
    assert client.get("/api/v1/tubes?skip=-1", headers=op).status_code == 422
    assert client.get("/api/v1/tubes?limit=1", headers=op).json()["data"].__len__() <= 1
