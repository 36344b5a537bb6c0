"""A served stack for the dashboard and viewer tests, and Debian's Chromium driven by Playwright.

``served``: the embedded stack of tests/backend (SQLite + local broker in a temp data dir) run
as real processes: ``tubewatch serve`` (API, a Celery worker and the viewer it starts), with
the demo's simulated corridor (1.9 million points per scan, so the viewer's 2M-point case)
uploaded by a mover and compared by the worker. Nothing is faked.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from PIL import Image

from tests.backend.stack import ROOT, Stack, auth, free_port, make_stack, wait_for_comparison

CHROMIUM = "/usr/bin/chromium"
# From the browser-testing notes: software WebGL, and no traffic to hosts this machine lacks.
CHROMIUM_ARGS = [
    "--headless=new",
    "--no-sandbox",
    "--disable-gpu",
    "--enable-unsafe-swiftshader",
    "--use-angle=swiftshader",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--window-size=1280,800",
]
VIEWPORT = {"width": 1280, "height": 800}


@dataclass
class Process:
    process: subprocess.Popen[bytes]
    log: Path

    def tail(self, n: int = 60) -> str:
        text = self.log.read_text(errors="replace") if self.log.exists() else ""
        return "\n".join(text.splitlines()[-n:])

    def stop(self) -> None:
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
            try:
                self.process.wait(60)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()


@dataclass
class Served:
    stack: Stack
    base: str
    viewer_base: str
    viewer_internal_port: int
    tokens: dict[str, str]
    tube_id: int
    segment_ids: list[int]
    comparison: dict[str, Any]
    anomalies: list[dict[str, Any]]
    processes: list[Process] = field(default_factory=list)

    def http(self, role: str = "operator") -> httpx.Client:
        return httpx.Client(base_url=self.base, headers=auth(self.tokens[role]), timeout=60.0)


def _start(cmd: list[str], env: dict[str, str], log: Path) -> Process:
    with log.open("ab") as out:
        process = subprocess.Popen(cmd, env=env, cwd=ROOT, stdout=out, stderr=subprocess.STDOUT)
    return Process(process, log)


def _wait_healthy(base: str, server: Process, admin: str, timeout_s: float = 120.0) -> None:
    deadline = time.monotonic() + timeout_s
    while True:
        assert server.process.poll() is None, server.tail()
        try:
            # The worker count is an admin's detail.
            health = httpx.get(f"{base}/api/v1/health", headers=auth(admin), timeout=2).json()
            if health["status"] == "ok" and health["workers"] >= 1:
                return
        except (httpx.HTTPError, ValueError, KeyError):
            pass
        assert time.monotonic() < deadline, server.tail()
        time.sleep(0.3)


def _wait_viewer(viewer: Process, timeout_s: float = 60.0) -> int:
    """The internal viser port the viewer prints once its gate listens."""
    deadline = time.monotonic() + timeout_s
    while True:
        assert viewer.process.poll() is None, viewer.tail()
        found = re.search(r"viser behind it on 127\.0\.0\.1:(\d+)", viewer.tail(200))
        if found:
            return int(found.group(1))
        assert time.monotonic() < deadline, viewer.tail()
        time.sleep(0.2)


def _demo_pair(out: Path) -> tuple[Path, Path]:
    from apps.demo import demo_params
    from tubewatch.io import write_point_cloud
    from tubewatch.simulate import simulate_pair, write_pair

    files = write_pair(simulate_pair(demo_params()), out, lambda p, c: write_point_cloud(p, c))
    return files.reference, files.comparison


@pytest.fixture(scope="session")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Served]:
    tmp = tmp_path_factory.mktemp("frontend")
    with make_stack("embedded", tmp / "data") as stack:
        port, viewer_port = free_port(), free_port()
        base, viewer_base = f"http://127.0.0.1:{port}", f"http://127.0.0.1:{viewer_port}"
        env = dict(stack.env)
        env["TUBEWATCH_MAX_UPLOAD_BYTES"] = str(128 * 1024 * 1024)  # the 2M-point scans
        env["TUBEWATCH_VIEWER_URL"] = viewer_base
        tokens = {role: stack.token(role) for role in ("mover", "operator", "admin")}
        processes: list[Process] = []
        try:
            # As a user starts it: `tubewatch serve` runs the API, a worker and the viewer.
            server = _start(
                [sys.executable, "-m", "backend.cli", "serve", "--port", str(port)]
                + ["--data-dir", str(stack.data_dir), "--workers", "1"]
                + ["--viewer-port", str(viewer_port)],
                env,
                tmp / "serve.log",
            )
            processes.append(server)
            _wait_healthy(base, server, tokens["admin"])
            internal = _wait_viewer(server)
            reference, comparison = _demo_pair(tmp / "pair")
            with httpx.Client(base_url=base, timeout=300.0) as http:
                a = auth(tokens["admin"])
                tube = http.post("/api/v1/tubes", headers=a, json={"name": "demo corridor"})
                assert tube.status_code == 201, tube.text
                segment_ids = []
                for name, lo, hi in (("S01", 0.0, 15.0), ("S02", 15.0, 30.0)):
                    r = http.post(
                        f"/api/v1/tubes/{tube.json()['id']}/segments",
                        headers=a,
                        json={"name": name, "chainage_start_m": lo, "chainage_end_m": hi},
                    )
                    assert r.status_code == 201, r.text
                    segment_ids.append(r.json()["id"])
                uploaded = []
                for path, kind in ((reference, "reference"), (comparison, "comparison")):
                    with path.open("rb") as f:
                        r = http.post(
                            f"/api/v1/segments/{segment_ids[0]}/scans",
                            headers=auth(tokens["mover"]),
                            files={"file": (path.name, f, "application/octet-stream")},
                            data={"kind": kind},
                        )
                    assert r.status_code == 201, r.text
                    uploaded.append(r.json())
                job = uploaded[1]["comparison"]
                assert job is not None, uploaded[1]["note"]
                done = wait_for_comparison(http, tokens["operator"], job["id"], timeout_s=600)
                assert done["status"] == "done", done["error"]
                anomalies = http.get(
                    f"/api/v1/comparisons/{job['id']}/anomalies", headers=auth(tokens["operator"])
                ).json()["data"]
            yield Served(
                stack,
                base,
                viewer_base,
                internal,
                tokens,
                tube.json()["id"],
                segment_ids,
                done,
                anomalies,
                processes,
            )
        finally:
            for p in reversed(processes):
                p.stop()


@pytest.fixture(scope="module")
def chromium(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    """A persistent Chromium context (a new, empty user-data dir), headless, software WebGL."""
    if not Path(CHROMIUM).exists():
        message = f"{CHROMIUM} is absent: `make venv-browser` (scripts/bootstrap.sh --browser)"
        if os.environ.get("CI"):
            pytest.fail(message)
        pytest.skip(message)
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        context = p.chromium.launch_persistent_context(
            str(tmp_path_factory.mktemp("chromium-profile")),
            executable_path=CHROMIUM,
            args=CHROMIUM_ARGS,
            headless=True,
            viewport=VIEWPORT,
            accept_downloads=True,
        )
        try:
            yield context
        finally:
            context.close()


# --- pictures ---------------------------------------------------------------------------

SCENE_BOX = (80, 200, 930, 800)
"""Where the viewer's 3D scene shows in a 1280 x 800 screenshot: left of viser's side panel,
below the software-WebGL notice, right of where viser may draw its (pure RGB) axes widget."""


def colour_counts(png: Path, box: tuple[int, int, int, int] = SCENE_BOX) -> dict[str, int]:
    """Pixels near pure blue, green, red, the deviation map's grey and the envelope's purple."""
    a = np.asarray(Image.open(png).convert("RGB").crop(box)).astype(np.int32)
    r, g, b = a[..., 0], a[..., 1], a[..., 2]
    return {
        "blue": int(((b > 180) & (r < 70) & (g < 130)).sum()),
        "green": int(((g > 150) & (r < 70) & (b < 70)).sum()),
        "red": int(((r > 180) & (g < 70) & (b < 70)).sum()),
        "grey": int(((abs(r - 150) < 12) & (abs(g - 150) < 12) & (abs(b - 150) < 12)).sum()),
        "purple": int(((abs(r - 170) < 40) & (g < 60) & (b > 180)).sum()),  # the envelope
    }
