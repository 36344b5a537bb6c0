"""The dashboard's API on a served stack: viewer links and tickets, reports, profiles, the page."""

from __future__ import annotations

import csv
import io
import time
from datetime import UTC, datetime

import httpx
import numpy as np
import pytest

from backend.core.security import ticket_signature
from backend.services.reports import CSV_COLUMNS
from tests.backend.stack import auth, npz_arrays
from tests.frontend.conftest import Served

pytestmark = pytest.mark.slow
TICKET = "X-Viewer-Ticket"


def _link(served: Served, token: str | None = None) -> httpx.Response:
    headers = auth(token or served.tokens["operator"])
    cid = served.comparison["id"]
    return httpx.post(f"{served.base}/api/v1/comparisons/{cid}/viewer-link", headers=headers)


def _session(served: Served, ticket: str | None, **headers: str) -> httpx.Response:
    h = dict(headers)
    if ticket is not None:
        h[TICKET] = ticket
    return httpx.get(f"{served.base}/api/v1/viewer/session", headers=h)


def _signed(served: Served, comparison_id: int, expires: int, token_id: int) -> str:
    key = (served.stack.data_dir / "secrets" / "viewer-link.key").read_text().strip().encode()
    payload = f"v1.{comparison_id}.{expires}.{token_id}"
    return f"{payload}.{ticket_signature(key, payload)}"


def test_viewer_links_need_an_operator(served: Served) -> None:
    cid = served.comparison["id"]
    assert httpx.post(f"{served.base}/api/v1/comparisons/{cid}/viewer-link").status_code == 401
    assert _link(served, served.tokens["mover"]).status_code == 403
    r = _link(served)
    assert r.status_code == 201, r.text
    link = r.json()
    assert link["url"] == f"{served.viewer_base}/view/{link['ticket']}"
    expires = datetime.fromisoformat(link["expires_at"].replace("Z", "+00:00"))
    assert 0 < (expires - datetime.now(UTC)).total_seconds() <= 600, "short-lived"


def test_a_ticket_opens_its_comparison_and_nothing_else(served: Served) -> None:
    ticket = _link(served).json()["ticket"]
    r = _session(served, ticket)
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["comparison"]["id"] == served.comparison["id"]
    assert [a["id"] for a in body["anomalies"]] == [a["id"] for a in served.anomalies]
    assert body["envelope"] is None and abs(body["chainage_offset_m"]) < 1e-9
    by_ticket = httpx.get(f"{served.base}/api/v1/viewer/viewer.npz", headers={TICKET: ticket})
    assert by_ticket.status_code == 200
    with served.http() as http:
        by_token = http.get(f"/api/v1/comparisons/{served.comparison['id']}/viewer.npz")
    assert by_ticket.headers["X-Content-SHA256"] == by_token.headers["X-Content-SHA256"]
    a, b = npz_arrays(by_ticket.content), npz_arrays(by_token.content)
    assert a["comparison_points"].dtype == np.float32
    assert np.array_equal(a["comparison_points"], b["comparison_points"])

    cid, expires, tid, signature = ticket.split(".")[1:]
    forged_sig = ("A" if signature[0] != "A" else "B") + signature[1:]
    refused = {
        "no ticket": _session(served, None),
        "a bearer token is not a ticket": _session(
            served, None, Authorization=f"Bearer {served.tokens['operator']}"
        ),
        "forged signature": _session(served, f"v1.{cid}.{expires}.{tid}.{forged_sig}"),
        "another comparison": _session(served, f"v1.{int(cid) + 1}.{expires}.{tid}.{signature}"),
        "a later expiry": _session(served, f"v1.{cid}.{int(expires) + 60}.{tid}.{signature}"),
        "garbage": _session(served, "hello"),
    }
    for why, response in refused.items():
        assert response.status_code == 401, why
    points = f"{served.base}/api/v1/viewer/viewer.npz"
    assert httpx.get(points).status_code == 401
    assert (
        httpx.get(points, headers={TICKET: f"v1.{cid}.{expires}.{tid}.{forged_sig}"}).status_code
        == 401
    )


def test_expired_and_revoked_tickets_are_refused(served: Served) -> None:
    _link(served)  # the server's key exists once it has signed a link
    with served.http("admin") as admin:
        me = admin.get("/api/v1/tokens").json()["data"]
        operator_id = next(t["id"] for t in me if t["role"] == "operator" and not t["revoked_at"])
        cid = served.comparison["id"]
        assert _session(served, _signed(served, cid, int(time.time()) + 60, operator_id)).is_success
        expired = _signed(served, cid, int(time.time()) - 1, operator_id)
        assert _session(served, expired).status_code == 401

        extra = admin.post("/api/v1/tokens", json={"role": "operator", "name": "soon gone"})
        ticket = _link(served, extra.json()["token"]).json()["ticket"]
        assert _session(served, ticket).status_code == 200
        assert admin.delete(f"/api/v1/tokens/{extra.json()['id']}").status_code == 200
        assert _session(served, ticket).status_code == 401, "revoking the token ends its links"


def test_csv_report_lists_the_anomalies(served: Served) -> None:
    cid = served.comparison["id"]
    with served.http() as http:
        r = http.get(f"/api/v1/comparisons/{cid}/report.csv")
        mover = http.get(
            f"/api/v1/comparisons/{cid}/report.csv", headers=auth(served.tokens["mover"])
        )
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/csv")
    assert f"comparison-{cid}.csv" in r.headers["content-disposition"]
    rows = list(csv.DictReader(io.StringIO(r.text)))
    assert rows and tuple(rows[0].keys()) == CSV_COLUMNS
    assert [int(x["anomaly_id"]) for x in rows] == [a["id"] for a in served.anomalies]
    for row, a in zip(rows, served.anomalies, strict=True):
        assert row["kind"] == a["kind"] and abs(float(row["chainage_m"]) - a["chainage_m"]) < 1e-3
    assert mover.status_code == 403


def test_pdf_report(served: Served) -> None:
    with served.http() as http:
        r = http.get(f"/api/v1/comparisons/{served.comparison['id']}/report.pdf")
    assert r.status_code == 200 and r.headers["content-type"] == "application/pdf"
    assert r.content.startswith(b"%PDF-") and len(r.content) > 5000


def test_deviation_profile_shows_the_anomalies(served: Served) -> None:
    cid = served.comparison["id"]
    with served.http() as http:
        p = http.get(f"/api/v1/comparisons/{cid}/deviation-profile", params={"bin_m": 0.5}).json()
        bad = http.get(f"/api/v1/comparisons/{cid}/deviation-profile", params={"bin_m": 0})
    assert bad.status_code == 422
    chain = np.asarray(p["chainage_m"])
    assert p["bin_m"] == 0.5 and p["threshold_mm"] == pytest.approx(20.0)
    assert chain.min() < 1.0 and chain.max() > 14.0, "the whole 15 m segment"
    peak = np.fmax(
        np.array(p["comparison_max_mm"], dtype=float), np.array(p["reference_max_mm"], dtype=float)
    )
    checked = 0
    for a in served.anomalies:
        if a["kind"] not in ("appeared", "missing"):
            continue  # a displaced object's deviation is measured between its two positions
        checked += 1
        # The bins over the anomaly's extent hold its points, so its largest deviation.
        near = (chain + 0.25 >= a["bbox_min"][0]) & (chain - 0.25 <= a["bbox_max"][0])
        assert near.any()
        assert np.nanmax(peak[near]) >= 1000 * a["max_deviation_m"] - 0.01, a["kind"]
    assert checked >= 1


def test_tube_profile_is_in_tube_chainage(served: Served) -> None:
    with served.http() as http:
        t = http.get(f"/api/v1/comparisons/{served.comparison['id']}/tube-profile").json()
    assert len(t["chainage_m"]) == len(t["width_m"]) == len(t["gradient_percent"]) > 5
    assert all(0.0 <= c <= 15.0 for c in t["chainage_m"] if c is not None)
    # The demo corridor is a box 2.2 m wide: a width, and no diameter or ovality.
    assert t["section"] == "rectangular"
    assert 2.15 < np.nanmean([w for w in t["width_m"] if w is not None]) < 2.25
    assert all(d is None for d in t["diameter_m"]) and all(o is None for o in t["ovality"])


def test_the_page_is_served_locally_with_a_strict_policy(served: Served) -> None:
    r = httpx.get(f"{served.base}/dashboard")
    assert r.status_code in (307, 308) and r.headers["location"].endswith("/dashboard/")
    page = httpx.get(f"{served.base}/dashboard/")
    assert page.status_code == 200 and "<title>TubeWatch</title>" in page.text
    assert "default-src 'self'" in page.headers["content-security-policy"]
    for asset in ("dashboard.js", "plots.js", "dashboard.css"):
        assert httpx.get(f"{served.base}/dashboard/{asset}").status_code == 200
    assert "http" not in page.text.replace("http-equiv", ""), "no external resources"
