"""History of a segment: the same object run to run, re-baselining on record, geometry over
time and the tube's overview, on both databases."""

from __future__ import annotations

import uuid
from typing import Any

import sqlalchemy as sa
from fastapi.testclient import TestClient

from backend.core.db import make_sessionmaker
from backend.models import Anomaly, AnomalyTrack, Segment
from backend.services.history import track_comparison
from tests.backend.history_runs import Sighting, add_reference, add_run
from tests.backend.stack import Stack, auth

# An object seen, then seen larger, then no more; another appearing in the second run.
A1 = Sighting((2.00, 0.4, 0.3), 0.10, 0.030)
A2 = Sighting((2.03, 0.4, 0.3), 0.25, 0.060)  # the same object, grown
B2 = Sighting((6.00, -0.5, 1.0), 0.12, 0.040)
B3 = Sighting((6.02, -0.5, 1.0), 0.12, 0.041)  # the same object, the same size
RUNS = [[A1], [A2, B2], [B3]]


def _segment(client: TestClient, admin: str, name: str = "S01", start: float = 0.0) -> int:
    tube = client.post(
        "/api/v1/tubes", headers=auth(admin), json={"name": f"tube-{uuid.uuid4().hex[:8]}"}
    ).json()
    r = client.post(
        f"/api/v1/tubes/{tube['id']}/segments",
        headers=auth(admin),
        json={"name": name, "chainage_start_m": start, "chainage_end_m": start + 10.0},
    )
    assert r.status_code == 201, r.text
    return int(r.json()["id"])


def _runs(stack: Stack, segment_id: int, order: list[int]) -> list[int]:
    """Reference, then RUNS as comparisons finishing in ``order``; comparison ids by run."""
    engine = stack.engine()
    try:
        with make_sessionmaker(engine)() as session:
            segment = session.get(Segment, segment_id)
            assert segment is not None
            add_reference(session, segment)
            made = {i: add_run(session, segment, RUNS[i], day=i + 1, track=False) for i in range(3)}
            for i in order:  # workers may finish in any order
                track_comparison(session, made[i].id)
                session.commit()
            return [made[i].id for i in range(3)]
    finally:
        engine.dispose()


def _timeline(client: TestClient, operator: str, track_id: int) -> list[tuple[str, int | None]]:
    r = client.get(f"/api/v1/tracks/{track_id}", headers=auth(operator))
    assert r.status_code == 200, r.text
    return [(e["state"], e["comparison_id"]) for e in r.json()["timeline"]]


def _tracks(client: TestClient, operator: str, segment_id: int) -> list[dict[str, Any]]:
    r = client.get(f"/api/v1/segments/{segment_id}/tracks", headers=auth(operator))
    assert r.status_code == 200, r.text
    return sorted(r.json()["data"], key=lambda t: t["chainage_m"])


def test_an_object_is_followed_new_growing_gone_across_three_runs(
    client: TestClient, stack: Stack, tokens: dict[str, str]
) -> None:
    segment_id = _segment(client, tokens["admin"])
    c1, c2, c3 = _runs(stack, segment_id, [0, 1, 2])
    a, b = _tracks(client, tokens["operator"], segment_id)
    assert a["status"] == "gone" and a["ended_comparison_id"] == c3
    assert a["occurrences"] == 2 and a["peak_deviation_m"] == 0.060
    assert _timeline(client, tokens["operator"], a["id"]) == [
        ("new", c1),
        ("growing", c2),
        ("gone", c3),
    ]
    assert b["status"] == "open" and b["latest_state"] == "persisting"
    assert _timeline(client, tokens["operator"], b["id"]) == [("new", c2), ("persisting", c3)]
    # Each anomaly names its track and its state.
    rows = client.get(f"/api/v1/comparisons/{c2}/anomalies", headers=auth(tokens["operator"]))
    states = {(x["track_id"], x["track_state"]) for x in rows.json()["data"]}
    assert states == {(a["id"], "growing"), (b["id"], "new")}


def test_tracks_do_not_depend_on_the_order_workers_finish(
    client: TestClient, stack: Stack, tokens: dict[str, str]
) -> None:
    in_order = _segment(client, tokens["admin"])
    shuffled = _segment(client, tokens["admin"])
    _runs(stack, in_order, [0, 1, 2])
    _runs(stack, shuffled, [2, 0, 1])

    def shape(segment_id: int) -> list[tuple[str, int, list[str]]]:
        out = []
        for t in _tracks(client, tokens["operator"], segment_id):
            states = [s for s, _ in _timeline(client, tokens["operator"], t["id"])]
            out.append((t["status"], t["occurrences"], states))
        return out

    assert shape(shuffled) == shape(in_order)
    engine = stack.engine()
    try:
        with make_sessionmaker(engine)() as session:
            # A rebuild leaves no orphan track behind.
            orphans = session.scalar(
                sa.select(sa.func.count())
                .select_from(AnomalyTrack)
                .where(
                    AnomalyTrack.segment_id == shuffled,
                    ~sa.exists().where(Anomaly.track_id == AnomalyTrack.id),
                )
            )
            assert orphans == 0
    finally:
        engine.dispose()


def test_rebaselining_keeps_the_old_reference_and_the_reason_on_record(
    client: TestClient, stack: Stack, tokens: dict[str, str]
) -> None:
    admin, operator = tokens["admin"], tokens["operator"]
    segment_id = _segment(client, admin)
    c1, c2, c3 = _runs(stack, segment_id, [0, 1, 2])
    before = client.get(f"/api/v1/segments/{segment_id}", headers=auth(operator)).json()
    old_reference = before["reference_scan_id"]
    comparison = client.get(f"/api/v1/comparisons/{c3}", headers=auth(operator)).json()

    url = f"/api/v1/segments/{segment_id}/rebaseline"
    refused = client.post(url, headers=auth(operator), json={"comparison_id": c3, "reason": "x1"})
    assert refused.status_code == 403
    no_reason = client.post(url, headers=auth(admin), json={"comparison_id": c3})
    assert no_reason.status_code == 422
    other = _segment(client, admin, "S02", 100.0)
    wrong = client.post(
        f"/api/v1/segments/{other}/rebaseline",
        headers=auth(admin),
        json={"comparison_id": c3, "reason": "wrong segment"},
    )
    assert wrong.status_code == 422 and f"segment {segment_id}" in wrong.json()["detail"]

    r = client.post(
        url, headers=auth(admin), json={"comparison_id": c3, "reason": "brackets refitted"}
    )
    assert r.status_code == 201, r.text
    change = r.json()
    assert change["previous_scan_id"] == old_reference
    assert change["scan_id"] == comparison["scan_id"] and change["comparison_id"] == c3
    after = client.get(f"/api/v1/segments/{segment_id}", headers=auth(operator)).json()
    assert after["reference_scan_id"] == comparison["scan_id"]
    again = client.post(url, headers=auth(admin), json={"comparison_id": c3, "reason": "twice"})
    assert again.status_code == 409

    # The object still open then is accepted into the new reference; the gone one stays gone.
    a, b = _tracks(client, operator, segment_id)
    assert a["status"] == "gone"
    assert b["status"] == "accepted" and b["reference_change_id"] == change["id"]
    assert _timeline(client, operator, b["id"])[-1] == ("accepted", None)

    # PUT .../reference still works, and is on record too.
    put = client.put(
        f"/api/v1/segments/{segment_id}/reference",
        headers=auth(admin),
        json={"scan_id": old_reference, "reason": "back to the first scan"},
    )
    assert put.status_code == 200, put.text
    history = client.get(
        f"/api/v1/segments/{segment_id}/reference-history", headers=auth(operator)
    ).json()
    assert [(h["scan_id"], h["reason"]) for h in history["data"]] == [
        (old_reference, "back to the first scan"),
        (comparison["scan_id"], "brackets refitted"),
        (old_reference, "the segment's first scan"),
    ]
    assert history["data"][1]["changed_by"] == "test admin"
    del c1, c2


def test_geometry_over_time_reports_only_what_the_section_has(
    client: TestClient, stack: Stack, tokens: dict[str, str]
) -> None:
    segment_id = _segment(client, tokens["admin"])
    round_tube = {
        "section": "circular",
        "diameter_m": {"mean": 3.50, "min": 3.49, "max": 3.51},
        "ovality": {"mean": 0.004, "min": 0.0, "max": 0.01},
        "gradient_percent": 0.10,
        "min_clearance_m": 0.20,
    }
    squeezed = {**round_tube, "diameter_m": {"mean": 3.47}, "min_clearance_m": 0.15}
    box = {
        "section": "rectangular",
        "diameter_m": {"mean": 2.9},
        "ovality": {"mean": 0.096},
        "width_m": {"mean": 2.20},
        "height_m": {"mean": 3.00},
        "gradient_percent": 0.0,
    }
    engine = stack.engine()
    try:
        with make_sessionmaker(engine)() as session:
            segment = session.get(Segment, segment_id)
            assert segment is not None
            add_reference(session, segment)
            add_run(
                session, segment, [], day=1, tube_summary=round_tube, scan_tube_summary=round_tube
            )
            add_run(
                session, segment, [], day=2, tube_summary=round_tube, scan_tube_summary=squeezed
            )
            add_run(session, segment, [], day=3, tube_summary=round_tube, scan_tube_summary=box)
    finally:
        engine.dispose()
    r = client.get(
        f"/api/v1/segments/{segment_id}/geometry-history", headers=auth(tokens["operator"])
    )
    assert r.status_code == 200, r.text
    points = r.json()["data"]
    assert [p["source"] for p in points] == ["reference", "comparison", "comparison", "comparison"]
    assert [p["diameter_m"] for p in points] == [3.50, 3.50, 3.47, None]
    assert points[0]["min_clearance_m"] is None  # the envelope is checked on comparison scans
    assert [p["min_clearance_m"] for p in points[1:]] == [0.20, 0.15, None]
    assert points[3]["section"] == "rectangular"
    assert points[3]["ovality"] is None and points[3]["diameter_m"] is None
    assert (points[3]["width_m"], points[3]["height_m"]) == (2.20, 3.00)
    assert points[1]["width_m"] is None


def test_the_tube_overview_lists_segments_with_runs_tracks_and_trend(
    client: TestClient, stack: Stack, tokens: dict[str, str]
) -> None:
    admin, operator = tokens["admin"], tokens["operator"]
    tube = client.post(
        "/api/v1/tubes", headers=auth(admin), json={"name": f"tube-{uuid.uuid4().hex[:8]}"}
    ).json()
    ids = []
    for name, start in (("S02", 10.0), ("S01", 0.0), ("S03", 20.0)):
        r = client.post(
            f"/api/v1/tubes/{tube['id']}/segments",
            headers=auth(admin),
            json={"name": name, "chainage_start_m": start, "chainage_end_m": start + 10.0},
        )
        ids.append(r.json()["id"])
    _runs(stack, ids[1], [0, 1, 2])  # S01: three runs
    r = client.get(f"/api/v1/tubes/{tube['id']}/overview", headers=auth(operator))
    assert r.status_code == 200, r.text
    body = r.json()
    assert [s["segment"]["name"] for s in body["segments"]] == ["S01", "S02", "S03"]
    assert (body["chainage_start_m"], body["chainage_end_m"]) == (0.0, 30.0)
    s01, s02 = body["segments"][0], body["segments"][1]
    assert s01["anomaly_counts"] == [1, 2, 1] and s01["trend"] == "falling"
    assert s01["open_tracks"] == 1 and s01["new_tracks"] == 0
    assert s01["last_run"]["measured_at"].startswith("2026-03-04")
    assert s01["latest_comparison"]["anomaly_count"] == 1
    assert s02["last_run"] is None and s02["trend"] == "none" and s02["anomaly_counts"] == []
    assert client.get("/api/v1/tubes/999999/overview", headers=auth(operator)).status_code == 404
