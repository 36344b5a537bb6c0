"""`tubewatch serve` as a user starts it: the API, and the viewer beside it (``--no-viewer``
leaves it out), with a banner naming the dashboard, API, docs and viewer, and viewer links
that point at the viewer it started."""

from __future__ import annotations

import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from backend.core.settings import Settings
from tests.backend.stack import ROOT, embedded_stack, free_port

pytestmark = pytest.mark.slow


def _serve(tmp: Path, *flags: str) -> tuple[subprocess.Popen[bytes], Path, str, int]:
    port, viewer_port = free_port(), free_port()
    with embedded_stack(tmp / "data") as stack:  # a migrated data directory; nothing to stop
        pass
    log = tmp / "serve.log"
    cmd = [sys.executable, "-m", "backend.cli", "serve", "--port", str(port), "--workers", "0"]
    cmd += ["--data-dir", str(stack.data_dir), "--viewer-port", str(viewer_port), *flags]
    with log.open("ab") as out:
        process = subprocess.Popen(cmd, env=stack.env, cwd=ROOT, stdout=out, stderr=out)
    base = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 60
    while True:
        assert process.poll() is None, log.read_text()
        try:
            if httpx.get(f"{base}/api/v1/health", timeout=2).status_code in (200, 503):
                break
        except httpx.HTTPError:
            pass
        assert time.monotonic() < deadline, log.read_text()
        time.sleep(0.2)
    return process, log, base, viewer_port


def _wait_for(predicate: object, log: Path, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():  # type: ignore[operator]
        assert time.monotonic() < deadline, log.read_text()
        time.sleep(0.2)


def _listening(port: int) -> bool:
    try:
        socket.create_connection(("127.0.0.1", port), timeout=1).close()
        return True
    except OSError:
        return False


def test_serve_starts_the_viewer_and_says_where_everything_is(tmp_path: Path) -> None:
    process, log, base, viewer_port = _serve(tmp_path)
    try:
        _wait_for(lambda: "TubeWatch viewer on" in log.read_text(errors="replace"), log)
        text = log.read_text(errors="replace")
        for line in (
            f"dashboard  {base}/dashboard/",
            f"API        {base}/api/v1",
            f"docs       {base}/docs (Swagger UI), {base}/redoc (ReDoc)",
            f"viewer     http://localhost:{viewer_port}/view/<ticket>",
        ):
            assert line in text, text
        # The viewer's gate answers: no link, no view; a forged link, refused.
        viewer = f"http://127.0.0.1:{viewer_port}"
        assert httpx.get(f"{viewer}/", timeout=5).status_code == 403
        assert httpx.get(f"{viewer}/view/not-a-ticket", timeout=5).status_code == 403
        assert httpx.get(f"{base}/", follow_redirects=False).headers["location"] == "/dashboard/"
    finally:
        process.terminate()
        assert process.wait(60) == 0
    # Stopping serve stops the viewer it started.
    _wait_for(lambda: not _listening(viewer_port), log, 30)


def test_no_viewer_leaves_it_out(tmp_path: Path) -> None:
    process, log, _base, viewer_port = _serve(tmp_path, "--no-viewer")
    try:
        time.sleep(1.0)
        assert "not started here (--no-viewer)" in log.read_text(errors="replace")
        assert not _listening(viewer_port)
    finally:
        process.terminate()
        process.wait(60)


def test_viewer_links_use_the_configured_viewer() -> None:
    assert Settings(viewer_url="https://view.example/").viewer_base_url == "https://view.example"
    assert (
        Settings(public_url="https://tw.example", viewer_port=9443).viewer_base_url
        == "https://tw.example:9443"
    )
    assert Settings().viewer_base_url == "http://localhost:8080"
