"""The service half of ``make demo``: the whole stack on the embedded default, used over HTTP.

``run_demo`` starts ``tubewatch serve`` in the background (API, a worker process, SQLite and
the local broker under ``data_dir``), makes the first admin token the way an operator would,
creates a tube with two segments, uploads a reference and a comparison scan as a mover,
waits for the comparison the upload queued and prints its anomalies and the URLs.
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx

from backend.cli import create_admin_token
from backend.core.settings import Settings


def _wait_healthy(
    base: str, process: subprocess.Popen[bytes], log: Path, timeout_s: float, settings: Settings
) -> str:
    """Wait until the API is healthy, make the demo's admin token (the database is migrated
    by then), then wait for a worker (the count is an admin's detail); the token."""
    deadline = time.monotonic() + timeout_s
    admin: str | None = None
    while True:
        if process.poll() is not None:
            raise RuntimeError(f"the server exited ({process.returncode}); see {log}")
        try:
            headers = {"Authorization": f"Bearer {admin}"} if admin else {}
            health = httpx.get(f"{base}/api/v1/health", headers=headers, timeout=2.0).json()
            if health.get("status") == "ok" and admin is None:
                admin = create_admin_token(settings, "admin", "demo admin")
                continue
            if admin is not None and health.get("workers", 0) >= 1:
                return admin
        except (httpx.HTTPError, ValueError):
            pass
        if time.monotonic() > deadline:
            raise TimeoutError(
                f"the stack did not become healthy within {timeout_s:.0f} s; see {log}"
            )
        time.sleep(0.3)


def _simulated_pair(out: Path) -> tuple[Path, Path]:
    from apps.demo import demo_params
    from tubewatch.io import write_point_cloud
    from tubewatch.simulate import simulate_pair, write_pair

    files = write_pair(simulate_pair(demo_params()), out, lambda p, c: write_point_cloud(p, c))
    return files.reference, files.comparison


def _check(response: httpx.Response, expected: int) -> dict[str, Any]:
    if response.status_code != expected:
        raise RuntimeError(
            f"{response.request.method} {response.request.url} answered {response.status_code}: "
            f"{response.text[:500]}"
        )
    body: dict[str, Any] = response.json()
    return body


def stop_server(pid: int, timeout_s: float = 30.0) -> None:
    """Stop a server started by :func:`run_demo` with keep_running (SIGTERM, then SIGKILL)."""
    try:
        os.kill(pid, signal.SIGTERM)
    except ProcessLookupError:
        return
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return
        time.sleep(0.2)
    os.kill(pid, signal.SIGKILL)


def run_demo(
    data_dir: Path,
    port: int = 8000,
    *,
    keep_running: bool = False,
    reference: Path | None = None,
    comparison: Path | None = None,
    host: str = "127.0.0.1",
    timeout_s: float = 900.0,
    quiet: bool = False,
) -> dict[str, Any]:
    """Run the stack and one comparison through the HTTP API; returns what it made.

    reference, comparison: point-cloud files to upload (default: a simulated pair).
    keep_running: leave the server running (its pid is returned as ``server_pid``).
    """

    def say(*parts: object) -> None:
        if not quiet:
            print(*parts, flush=True)

    data_dir = Path(data_dir).expanduser().resolve()
    data_dir.mkdir(parents=True, exist_ok=True)
    if reference is None or comparison is None:
        say("simulating a reference and a comparison scan ...")
        reference, comparison = _simulated_pair(data_dir / "simulated")

    env = os.environ.copy()
    env["TUBEWATCH_DATA_DIR"] = str(data_dir)
    log = data_dir / "serve.log"
    cmd = [sys.executable, "-m", "backend.cli", "serve", "--host", host, "--port", str(port)]
    cmd += ["--no-viewer"]  # the demo starts its own, below
    cmd += ["--data-dir", str(data_dir), "--workers", "1", "--migrate"]
    with log.open("ab") as out:
        process = subprocess.Popen(
            cmd, env=env, stdout=out, stderr=subprocess.STDOUT, start_new_session=keep_running
        )
    base = f"http://{host}:{port}"
    try:
        admin = _wait_healthy(base, process, log, 180.0, Settings(data_dir=data_dir))
        result = _exercise(base, admin, Path(reference), Path(comparison), timeout_s, say)
    except BaseException:
        process.terminate()
        process.wait(30)
        raise
    result.update(data_dir=str(data_dir), admin_token=admin, log=str(log))
    if keep_running:
        result["server_pid"] = process.pid
        # The 3D view behind the dashboard: its own process, reading from the API.
        viewer_log = data_dir / "viewer.log"
        with viewer_log.open("ab") as out:
            viewer = subprocess.Popen(
                [sys.executable, "-m", "apps.cli", "viewer", "--api", base],
                env=env,
                stdout=out,
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )
        result["viewer_pid"] = viewer.pid
        say(f"  operator token: {result['operator_token']}  (the dashboard asks for it)")
        say(
            f"the server (pid {process.pid}) and the viewer (pid {viewer.pid}) keep running; "
            f"stop them with: kill {process.pid} {viewer.pid}"
        )
    else:
        process.terminate()
        process.wait(60)
    return result


def _exercise(
    base: str,
    admin: str,
    reference: Path,
    comparison: Path,
    timeout_s: float,
    say: Callable[..., None],
) -> dict[str, Any]:
    from tubewatch.io import describe

    info = describe(reference)
    if info.bbox_min is None or info.bbox_max is None:
        raise ValueError(f"{reference} holds no finite points")
    start = math.floor(info.bbox_min[0])
    end = max(math.ceil(info.bbox_max[0]), start + 1)
    with httpx.Client(base_url=base, timeout=120.0) as http:
        a = {"Authorization": f"Bearer {admin}"}
        mover = _check(http.post("/api/v1/tokens", headers=a, json={"role": "mover"}), 201)
        operator = _check(http.post("/api/v1/tokens", headers=a, json={"role": "operator"}), 201)
        m = {"Authorization": f"Bearer {mover['token']}"}
        o = {"Authorization": f"Bearer {operator['token']}"}
        name = f"demo tube {time.strftime('%Y-%m-%d %H:%M:%S')}"
        tube = _check(http.post("/api/v1/tubes", headers=a, json={"name": name}), 201)
        segments = [
            _check(
                http.post(
                    f"/api/v1/tubes/{tube['id']}/segments",
                    headers=a,
                    json={"name": seg_name, "chainage_start_m": lo, "chainage_end_m": hi},
                ),
                201,
            )
            for seg_name, lo, hi in [("S01", start, end), ("S02", end, end + (end - start))]
        ]
        seg = segments[0]["id"]
        uploaded = []
        for path, kind in ((reference, "reference"), (comparison, "comparison")):
            with path.open("rb") as f:
                r = http.post(
                    f"/api/v1/segments/{seg}/scans",
                    headers=m,
                    files={"file": (path.name, f, "application/octet-stream")},
                    data={"kind": kind, "mover_run_id": f"demo-{kind}"},
                )
            uploaded.append(_check(r, 201))
            say(f"uploaded {path.name} as {kind}: scan {uploaded[-1]['id']}")
        job = uploaded[1]["comparison"]
        if job is None:
            raise RuntimeError(f"the comparison upload queued nothing: {uploaded[1]['note']}")
        deadline = time.monotonic() + timeout_s
        while job["status"] not in ("done", "failed"):
            if time.monotonic() > deadline:
                raise TimeoutError(f"comparison {job['id']} still {job['status']}")
            time.sleep(0.5)
            job = _check(http.get(f"/api/v1/comparisons/{job['id']}", headers=o), 200)
        anomalies = _check(http.get(f"/api/v1/comparisons/{job['id']}/anomalies", headers=o), 200)
    say(f"comparison {job['id']}: {job['status']}" + (f" ({job['error']})" if job["error"] else ""))
    for x in anomalies["data"]:
        say(
            f"  {x['kind']:<10} {x['severity']:<8} chainage {x['chainage_m']:8.3f} m  "
            f"max deviation {1000 * x['max_deviation_m']:6.1f} mm  {x['n_points']} points"
        )
    urls = {
        "dashboard_url": f"{base}/dashboard/#comparison={job['id']}",
        "api_url": base,
        "docs_url": f"{base}/docs",
        "comparison_url": f"{base}/api/v1/comparisons/{job['id']}",
        "viewer_url": f"{base}/api/v1/comparisons/{job['id']}/viewer.npz",
    }
    for key, url in urls.items():
        say(f"{key.replace('_url', ''):>10}: {url}")
    return {
        **urls,
        "tube_id": tube["id"],
        "segment_ids": [s["id"] for s in segments],
        "scan_ids": [u["id"] for u in uploaded],
        "comparison_id": job["id"],
        "comparison": job,
        "anomalies": anomalies["data"],
        "operator_token": operator["token"],
    }
