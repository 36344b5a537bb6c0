"""The operators' history pages in Debian's Chromium: the tube overview as the landing page,
one object's history across three runs, and re-baselining by an admin.

The runs of the history tests are written into the served stack's database (rows as the worker
writes them, tracked by the worker's own function): what is tested is the history, not what a
detection finds.
"""

from __future__ import annotations

import uuid
from pathlib import Path
from typing import Any

import pytest
from playwright.sync_api import Page, expect

from backend.core.db import make_sessionmaker
from backend.models import Segment
from tests.backend.history_runs import Sighting, add_reference, add_run
from tests.frontend.conftest import Served

pytestmark = pytest.mark.browser


def _sign_in(page: Page, served: Served, role: str = "operator", hash: str = "") -> None:
    page.goto(f"{served.base}/dashboard/{hash}")
    page.fill("#token", served.tokens[role])
    page.click("#sign-in-form button[type=submit]")
    expect(page.locator("#app")).to_be_visible()


@pytest.fixture(scope="module")
def history(served: Served) -> dict[str, Any]:
    """A segment of the served tube with a reference and three runs: an object seen, seen
    larger, then gone; another seen in the second and third runs."""
    with served.http("admin") as http:
        start = 100.0 + 20 * (uuid.uuid4().int % 100)
        r = http.post(
            f"/api/v1/tubes/{served.tube_id}/segments",
            json={"name": f"H{uuid.uuid4().hex[:4]}", "chainage_start_m": start,
                  "chainage_end_m": start + 10.0},
        )  # fmt: skip
        assert r.status_code == 201, r.text
        segment_id = r.json()["id"]
    engine = served.stack.engine()
    try:
        with make_sessionmaker(engine)() as session:
            segment = session.get(Segment, segment_id)
            assert segment is not None
            add_reference(session, segment)
            runs = [
                [Sighting((2.0, 0.4, 0.3), 0.10, 0.030)],
                [Sighting((2.03, 0.4, 0.3), 0.25, 0.060), Sighting((6.0, -0.5, 1.0), 0.12, 0.04)],
                [Sighting((6.02, -0.5, 1.0), 0.12, 0.041)],
            ]
            ids = [add_run(session, segment, s, day=i + 1).id for i, s in enumerate(runs)]
    finally:
        engine.dispose()
    with served.http() as http:
        tracks = http.get(f"/api/v1/segments/{segment_id}/tracks").json()["data"]
    by_chainage = sorted(tracks, key=lambda t: t["chainage_m"])
    return {"segment_id": segment_id, "comparisons": ids, "tracks": by_chainage}


def test_the_overview_is_the_landing_page_and_leads_to_a_segment(
    served: Served, history: dict[str, Any], chromium: Any, artifacts_dir: Path
) -> None:
    page = chromium.new_page()
    _sign_in(page, served)
    expect(page.locator("#overview")).to_be_visible()
    strip = page.locator("#overview-strip svg")
    expect(strip.locator("g.segment")).to_have_count(len(served.segment_ids) + 1)
    mine = strip.locator(f"g.segment[data-segment-id='{history['segment_id']}']")
    expect(mine).to_have_class("segment open")  # one object still open, no alarm rule hit
    row = page.locator(f"#overview-table tr[data-segment-id='{history['segment_id']}']")
    expect(row).to_contain_text("1 \u2192 2 \u2192 1")  # anomalies of its three runs
    expect(row.locator("td.trend")).to_have_text("falling")
    # The demo segment has its comparison; the empty one says it has no run.
    empty = page.locator(f"#overview-table tr[data-segment-id='{served.segment_ids[1]}']")
    expect(empty).to_be_visible()
    expect(page.locator("#overview-strip .legend-item, #overview p.legend")).not_to_have_count(0)
    page.screenshot(path=str(artifacts_dir / "dashboard-overview.png"), full_page=True)
    mine.click()
    expect(page.locator("#segment-view")).to_be_visible()
    expect(page.locator("#tracks tbody tr")).to_have_count(2)
    page.close()


def test_the_history_of_an_anomaly_across_three_runs(
    served: Served, history: dict[str, Any], chromium: Any, artifacts_dir: Path
) -> None:
    gone, kept = history["tracks"]
    c1, c2, c3 = history["comparisons"]
    page = chromium.new_page()
    _sign_in(page, served, hash=f"#segment={history['segment_id']}")
    row = page.locator(f"#tracks tr[data-track-id='{gone['id']}']")
    expect(row.locator(".track-status")).to_have_text("gone")
    expect(page.locator(f"#tracks tr[data-track-id='{kept['id']}'] .track-state")).to_have_text(
        "persisting"
    )
    row.locator("a").click()
    events = page.locator("#track-timeline li")
    expect(events).to_have_count(3)
    assert [events.nth(i).get_attribute("data-state") for i in range(3)] == [
        "new",
        "growing",
        "gone",
    ]
    expect(events.nth(2)).to_contain_text(f"comparison #{c3} no longer shows it")
    expect(events.nth(1)).to_contain_text("max 60.0 mm")
    # The timeline's plot: one dot per sighting, a legend with units.
    expect(page.locator("#track-plot circle.dot.s-cmp")).to_have_count(2)
    expect(page.locator("#track-plot .legend-item")).to_contain_text(["max |deviation| [mm]"])
    page.screenshot(path=str(artifacts_dir / "dashboard-track-history.png"), full_page=True)
    # From a comparison's anomaly list to the object's history.
    page.goto(f"{served.base}/dashboard/#comparison={c2}")
    cell = page.locator("#anomalies td.track-cell a").first
    expect(cell).to_be_visible()
    assert {page.locator("#anomalies td.track-cell a").nth(i).text_content() for i in range(2)} == {
        "growing",
        "new",
    }
    del c1
    page.close()


def test_an_admin_accepts_a_comparison_as_the_new_reference_with_a_reason(
    served: Served, history: dict[str, Any], chromium: Any, artifacts_dir: Path
) -> None:
    c3 = history["comparisons"][2]
    sid = history["segment_id"]
    with served.http() as http:
        before = http.get(f"/api/v1/segments/{sid}").json()["reference_scan_id"]
        scan_id = http.get(f"/api/v1/comparisons/{c3}").json()["scan_id"]
    # An operator is not offered it.
    page = chromium.new_page()
    _sign_in(page, served, hash=f"#comparison={c3}")
    expect(page.locator("#status")).to_have_text("done")
    expect(page.locator("#rebaseline-form")).to_be_hidden()
    page.close()

    page = chromium.new_page()
    _sign_in(page, served, role="admin", hash=f"#comparison={c3}")
    form = page.locator("#rebaseline-form")
    expect(form).to_be_visible()
    page.fill("#rebaseline-reason", "tray refitted after maintenance")
    form.locator("button[type=submit]").click()
    expect(page.locator("#rebaseline-result")).to_contain_text(
        f"Scan {scan_id} is now the reference"
    )
    page.goto(f"{served.base}/dashboard/#segment={sid}")
    first = page.locator("#references tbody tr").first
    expect(first).to_contain_text("tray refitted after maintenance")
    expect(first).to_contain_text(f"#{c3}")
    expect(
        page.locator(f"#tracks tr[data-track-id='{history['tracks'][1]['id']}'] .track-status")
    ).to_have_text("accepted")
    page.screenshot(path=str(artifacts_dir / "dashboard-rebaselined.png"), full_page=True)
    page.close()
    with served.http() as http:
        segment = http.get(f"/api/v1/segments/{sid}").json()
        changes = http.get(f"/api/v1/segments/{sid}/reference-history").json()["data"]
    assert segment["reference_scan_id"] == scan_id
    assert changes[0]["previous_scan_id"] == before and changes[0]["changed_by"] == "test admin"
