"""The operators' browser, driven by Playwright in Debian's Chromium (headless, software WebGL).

Screenshots go to test-artifacts/. The time to the viewer's first picture of the 2M-point
segment is printed (run with -s to see it), never asserted.
"""

from __future__ import annotations

import csv
import io
import re
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import pytest
from playwright.sync_api import Page, expect

from frontend.viewer import anomaly_label
from tests.backend.scenes import tube_scan
from tests.backend.stack import auth, cloud_bytes, upload, wait_for_comparison
from tests.frontend.conftest import Served, colour_counts

pytestmark = pytest.mark.browser
CENTRE = (520, 280, 760, 520)
"""The middle of a 1280 x 800 viewer screenshot: where the camera's look-at point is drawn."""


def _shoot_until(
    page: Page, path: Path, ok: Callable[[dict[str, int]], bool], timeout_s: float = 90.0
) -> tuple[dict[str, int], float]:
    """Screenshot until the colour counts satisfy ``ok``; returns the counts and the time."""
    start = time.monotonic()
    while True:
        page.screenshot(path=str(path))
        counts = colour_counts(path)
        if ok(counts):
            return counts, time.monotonic() - start
        if time.monotonic() - start > timeout_s:
            return counts, time.monotonic() - start
        time.sleep(0.25)


def _viewer_link(served: Served) -> str:
    r = httpx.post(
        f"{served.base}/api/v1/comparisons/{served.comparison['id']}/viewer-link",
        headers=auth(served.tokens["operator"]),
    )
    assert r.status_code == 201, r.text
    return r.json()["url"]


def _sign_in(page: Page, served: Served) -> None:
    page.goto(f"{served.base}/dashboard/")
    page.fill("#token", served.tokens["operator"])
    page.click("#sign-in-form button[type=submit]")
    expect(page.locator("#app")).to_be_visible()


def test_viewer_draws_reference_comparison_and_anomalies(
    served: Served, chromium: Any, artifacts_dir: Path
) -> None:
    page = chromium.new_page()
    url = _viewer_link(served)
    shot = artifacts_dir / "viewer-overview.png"
    connected: list[float] = []
    page.on(
        "console",
        lambda m: connected.append(time.monotonic()) if m.text.startswith("Connected!") else None,
    )
    start = time.monotonic()
    page.goto(url)
    counts, _ = _shoot_until(
        page, shot, lambda c: c["blue"] > 1000 and c["green"] > 1000 and c["red"] >= 20, 120
    )
    first_picture_s = time.monotonic() - start
    ws_s = f"{connected[0] - start:.1f} s" if connected else "?"
    print(
        f"\ntime to first picture (blue, green and red drawn) of comparison "
        f"{served.comparison['id']}, 3.7M points (1.9M per scan): {first_picture_s:.1f} s "
        f"(websocket connected after {ws_s}); counts {counts}; {shot.name}"
    )
    assert counts["blue"] > 1000 and counts["green"] > 1000 and counts["red"] >= 20, counts

    # viser's share button is hidden (its icon absent while the panel's other icons render).
    assert page.locator("svg[class*='tabler-icon-']").count() > 0
    assert page.locator("svg.tabler-icon-share").count() == 0

    # A click in the anomaly list flies the camera there: the anomaly, red, fills the middle.
    before = colour_counts(shot, CENTRE)["red"]
    target = max(served.anomalies, key=lambda a: a["n_points"])
    page.get_by_role("button", name=anomaly_label(target)).click()
    near_shot = artifacts_dir / "viewer-anomaly.png"
    near, _ = _shoot_until(
        page, near_shot, lambda c: colour_counts(near_shot, CENTRE)["red"] > 3 * before + 500, 30
    )
    print(f"red in the middle: {before} before, {colour_counts(near_shot, CENTRE)['red']} after")
    assert colour_counts(near_shot, CENTRE)["red"] > 3 * before + 500, near

    # The layer toggle hides the anomaly points, and brings them back.
    toggle = page.get_by_label(re.compile(r"^anomalies \("))
    toggle.uncheck()
    hidden, _ = _shoot_until(
        page,
        artifacts_dir / "viewer-anomalies-hidden.png",
        lambda c: c["red"] < near["red"] / 5,
        30,
    )
    assert hidden["red"] < near["red"] / 5, (near, hidden)
    toggle.check()

    # Deviation colouring on the fixed scale: the layer colours go, grey marks |d| < threshold.
    page.get_by_label("colour by").click()
    page.get_by_role("option", name="Deviation").click()
    expect(page.get_by_text("signed deviation [mm], clipped at")).to_be_visible()
    deviation, _ = _shoot_until(
        page,
        artifacts_dir / "viewer-deviation.png",
        lambda c: c["grey"] > 1000 and c["blue"] + c["green"] < (near["blue"] + near["green"]) / 20,
        30,
    )
    assert deviation["grey"] > 1000, deviation
    assert deviation["blue"] + deviation["green"] < (near["blue"] + near["green"]) / 20, deviation

    # The threshold slider recolours at once: at 1 mm hardly any point stays grey.
    slider = page.get_by_role("slider")
    slider.focus()
    slider.press("Home")
    expect(slider).to_have_attribute("aria-valuenow", "1")
    low, _ = _shoot_until(
        page,
        artifacts_dir / "viewer-deviation-1mm.png",
        lambda c: c["grey"] < deviation["grey"] / 3,
        30,
    )
    assert low["grey"] < deviation["grey"] / 3, (deviation, low)
    page.close()


def test_viewer_refuses_browsers_without_a_valid_link(
    served: Served, chromium: Any, artifacts_dir: Path
) -> None:
    page = chromium.new_page()
    forged = _viewer_link(served)[:-2] + "AA"
    for url in (f"{served.viewer_base}/", forged):
        response = page.goto(url)
        assert response is not None and response.status == 403, url
        expect(page.get_by_role("heading", name="Viewer link refused")).to_be_visible()
    page.screenshot(path=str(artifacts_dir / "viewer-refused.png"))

    # viser itself, behind the gate, gives a browser that reaches it directly no points either.
    page.goto(f"http://127.0.0.1:{served.viewer_internal_port}/")
    expect(page.get_by_text("Refused:")).to_be_visible(timeout=30_000)
    time.sleep(2)
    shot = artifacts_dir / "viewer-direct-refused.png"
    page.screenshot(path=str(shot))
    counts = colour_counts(shot)
    assert counts["blue"] < 50 and counts["green"] < 50 and counts["red"] < 50, counts
    page.close()


def test_dashboard_review_persists_and_reports_download(
    served: Served, chromium: Any, artifacts_dir: Path
) -> None:
    page = chromium.new_page()
    _sign_in(page, served)
    cid = served.comparison["id"]
    expect(page.locator("#tree")).to_contain_text("demo corridor")
    item = page.locator(f".comparison-item[data-comparison-id='{cid}']")
    expect(item.locator(".status")).to_have_text("done")
    assert item.locator("progress").evaluate("e => e.value") == 1
    item.click()

    rows = page.locator("#anomalies tbody tr")
    expect(rows).to_have_count(len(served.anomalies))
    first = served.anomalies[0]
    row = page.locator(f"#anomalies tr[data-anomaly-id='{first['id']}']")
    expect(row).to_contain_text(first["kind"])
    expect(row.locator(".review-status")).to_have_text("new")
    expect(page.locator("#registration")).to_contain_text("alignment error")
    for plot in ("#diameter-plot path.s-line", "#gradient-plot path.s-line"):
        assert len(page.locator(plot).get_attribute("d") or "") > 50, plot
    # The decision's picture: the tolerance band, the changed points' deviation, changed
    # points per metre (those in anomalies among them), each plot with its legend.
    # (the profile of 3.7 million points takes seconds the first time: wait for it)
    expect(page.locator("#deviation-plot polygon.band").first).to_be_attached(timeout=60_000)
    assert len(page.locator("#deviation-plot path.s-cmp").get_attribute("d") or "") > 5
    assert page.locator("#changed-plot rect.bar-anom").count() >= 1
    for plot, label in (
        ("#deviation-plot", "changed: appeared / moved in"),
        ("#changed-plot", "changed points in an anomaly"),
        ("#diameter-plot", "width [mm]"),
        ("#gradient-plot", "centreline gradient [%]"),
    ):
        assert label in (page.locator(f"{plot} .legend-item").all_text_contents()), plot
    expect(page.locator("#section-title")).to_contain_text("rectangular")
    expect(page.locator("#tube-summary")).not_to_contain_text("ovality")
    markers = page.locator("#deviation-plot text.marker")
    expect(markers).to_have_count(len(served.anomalies))

    row.locator("button[data-action=acknowledged]").click()
    expect(row.locator(".review-status")).to_have_text("acknowledged")
    page.screenshot(path=str(artifacts_dir / "dashboard-comparison.png"), full_page=True)

    page.reload()  # the token stays in sessionStorage, the comparison in the URL's hash
    expect(page.locator("#app")).to_be_visible()
    expect(row.locator(".review-status")).to_have_text("acknowledged")
    with served.http() as http:
        stored = http.get(f"/api/v1/anomalies/{first['id']}").json()
    assert stored["review_status"] == "acknowledged" and stored["reviewed_at"]

    with page.expect_download() as info:
        page.click("#download-csv")
    csv_path = artifacts_dir / f"comparison-{cid}.csv"
    info.value.save_as(csv_path)
    table = list(csv.DictReader(io.StringIO(csv_path.read_text())))
    assert [int(r["anomaly_id"]) for r in table] == [a["id"] for a in served.anomalies]
    assert next(r for r in table if int(r["anomaly_id"]) == first["id"])["review_status"] == (
        "acknowledged"
    )
    with page.expect_download() as info:
        page.click("#download-pdf")
    pdf_path = artifacts_dir / f"comparison-{cid}.pdf"
    info.value.save_as(pdf_path)
    assert pdf_path.read_bytes().startswith(b"%PDF-")

    # The 3D view sits beside it, through a fresh viewer link.
    page.click("#open-viewer")
    frame = page.locator("iframe#viewer")
    expect(frame).to_be_visible()
    assert (frame.get_attribute("src") or "").startswith(f"{served.viewer_base}/view/v1.{cid}.")
    expect(page.frame_locator("iframe#viewer").get_by_text("colour by")).to_be_visible(
        timeout=60_000
    )
    page.close()


def _small_pair(served: Served) -> int:
    """A 4 m tube scanned twice into segment S02, an obstacle added; the comparison scan's id.
    Uploading again is harmless: the same file is the same scan."""
    segment = served.segment_ids[1]
    with httpx.Client(base_url=served.base, timeout=60) as http:
        for kind, changed in (("reference", False), ("comparison", True)):
            content = cloud_bytes(tube_scan(changed=changed, seed=int(changed)))
            r = upload(
                http, served.tokens["mover"], segment, content, filename=f"{kind}.pcd", kind=kind
            )
            assert r.status_code in (200, 201), r.text
    return int(r.json()["id"])


def test_dashboard_shows_a_new_comparison_and_its_progress_live(
    served: Served, chromium: Any, artifacts_dir: Path
) -> None:
    page = chromium.new_page()
    _sign_in(page, served)
    segment = served.segment_ids[0]
    expect(
        page.locator(f".comparison-item[data-comparison-id='{served.comparison['id']}']")
    ).to_be_visible()
    # An operator asks for the 2M-point comparison again: several seconds of work to watch.
    with served.http() as http:
        r = http.post(
            f"/api/v1/segments/{segment}/comparisons",
            json={"scan_id": served.comparison["scan_id"]},
        )
        assert r.status_code == 202, r.text
    cid = r.json()["id"]
    item = page.locator(f".comparison-item[data-comparison-id='{cid}']")
    expect(item).to_be_visible(timeout=15_000)  # found by polling, no reload
    item.click()
    seen: list[tuple[str, float]] = []
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline:
        status = page.locator("#status").text_content() or ""
        state = (status, float(page.locator("#progress").evaluate("e => e.value")))
        if status and (not seen or seen[-1] != state):
            seen.append(state)
            if status == "running" and 0 < state[1] < 1:
                item.screenshot(path=str(artifacts_dir / "dashboard-running.png"))
        if status in ("done", "failed"):
            break
        time.sleep(0.1)
    print(f"\ncomparison {cid} as the dashboard showed it, without a reload: {seen}")
    assert seen[-1] == ("done", 1.0), seen
    assert any(s in ("queued", "running") for s, _ in seen[:-1]), seen
    expect(item.locator(".status")).to_have_text("done")
    expect(page.locator("#anomalies tbody tr").first).to_be_visible()
    page.screenshot(path=str(artifacts_dir / "dashboard-live.png"), full_page=True)
    page.close()


def test_viewer_outlines_the_clearance_envelope(
    served: Served, chromium: Any, artifacts_dir: Path
) -> None:
    scan_id = _small_pair(served)
    envelope = {"centre_yz_m": [0.0, 1.2], "radius_m": 0.9}
    with served.http() as http:
        r = http.post(
            f"/api/v1/segments/{served.segment_ids[1]}/comparisons",
            json={"scan_id": scan_id, "params": {"tube": {"envelope": envelope}}},
        )
        assert r.status_code == 202, r.text
        done = wait_for_comparison(http, served.tokens["operator"], r.json()["id"], 180)
        assert done["status"] == "done", done["error"]
        link = http.post(f"/api/v1/comparisons/{done['id']}/viewer-link").json()["url"]
    page = chromium.new_page()
    page.goto(link)
    expect(page.get_by_label("envelope", exact=True)).to_be_checked(timeout=60_000)
    counts, _ = _shoot_until(
        page, artifacts_dir / "viewer-envelope.png", lambda c: c["purple"] > 300, 60
    )
    assert counts["purple"] > 300, counts
    page.get_by_label("envelope", exact=True).uncheck()
    off, _ = _shoot_until(
        page, artifacts_dir / "viewer-envelope-off.png", lambda c: c["purple"] < 30, 30
    )
    assert off["purple"] < 30, off
    page.close()
