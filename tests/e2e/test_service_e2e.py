"""End to end over real HTTP: ``tubewatch serve`` (uvicorn + a Celery worker process), a tube and
segment, two simulated scans uploaded by a mover, the comparison the upload queued, and the
anomalies the simulator's truth says are there. On the embedded default and on PostgreSQL +
Redis; then ``apps.demo_stack.run_demo`` the way ``make demo`` calls it.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest

from tests.backend.stack import (
    MODES,
    ROOT,
    Stack,
    auth,
    free_port,
    make_stack,
    npz_arrays,
    wait_for_comparison,
)
from tubewatch.compare.pipeline import compare
from tubewatch.io import read_point_cloud, write_point_cloud
from tubewatch.simulate import (
    Change,
    Part,
    SceneParams,
    SensorParams,
    SimulationParams,
    simulate_pair,
    write_pair,
)

pytestmark = pytest.mark.slow

TOOL = Part(
    name="dropped_tool", category="object", centre_m=(2.2, 0.3, 0.05), size_m=(0.1, 0.08, 0.1)
)
CHANGES = (
    Change(kind="add", part=TOOL),
    Change(kind="remove", target="bracket_L01"),
    Change(kind="move", target="pillar_15", displacement_m=(0.0, 0.1, 0.0)),
)


@pytest.fixture(scope="module")
def pair_files(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, dict]:
    """A 4 m corridor before and after: a tool left on the floor, a bracket gone, a pillar moved."""
    params = SimulationParams(
        scene=SceneParams(kind="corridor", length_m=4.0),
        sensor=SensorParams(pulse_rate_hz=36_000.0),
        changes=CHANGES,
        seed=3,
    )
    pair = simulate_pair(params)
    files = write_pair(pair, tmp_path_factory.mktemp("pair"), lambda p, c: write_point_cloud(p, c))
    return files.reference, files.comparison, pair.truth


class Served:
    def __init__(self, stack: Stack, port: int) -> None:
        self.base = f"http://127.0.0.1:{port}"
        self.log = stack.data_dir / "serve.log"
        cmd = [sys.executable, "-m", "backend.cli", "serve", "--port", str(port), "--no-viewer"]
        cmd += ["--data-dir", str(stack.data_dir), "--workers", "1"]
        with self.log.open("ab") as out:
            self.process = subprocess.Popen(
                cmd, env=stack.env, cwd=ROOT, stdout=out, stderr=subprocess.STDOUT
            )
        admin = auth(stack.token("admin", "e2e health"))  # the worker count is an admin's
        deadline = time.monotonic() + 120
        while True:
            assert self.process.poll() is None, self.log_tail()
            try:
                health = httpx.get(f"{self.base}/api/v1/health", headers=admin, timeout=2).json()
                if health["status"] == "ok" and health["workers"] >= 1:
                    return
            except (httpx.HTTPError, ValueError, KeyError):
                pass
            assert time.monotonic() < deadline, self.log_tail()
            time.sleep(0.3)

    def log_tail(self) -> str:
        text = self.log.read_text(errors="replace") if self.log.exists() else ""
        worker = self.log.parent / "worker.log"
        if worker.exists():
            text += "\n--- worker ---\n" + worker.read_text(errors="replace")
        return "\n".join(text.splitlines()[-80:])

    def stop(self) -> int:
        self.process.send_signal(signal.SIGTERM)
        return self.process.wait(60)


@pytest.fixture(params=MODES)
def served(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[tuple[Stack, Served]]:
    with make_stack(request.param, tmp_path / "data") as stack:
        server = Served(stack, free_port())
        try:
            yield stack, server
        finally:
            if server.process.poll() is None:
                server.stop()


def _near(centroid: list[float], box: dict, margin: float) -> bool:
    lo, hi = np.asarray(box["min"]) - margin, np.asarray(box["max"]) + margin
    return bool(np.all((np.asarray(centroid) >= lo) & (np.asarray(centroid) <= hi)))


def test_two_simulated_scans_over_http_give_the_expected_anomalies(
    served: tuple[Stack, Served], pair_files: tuple[Path, Path, dict]
) -> None:
    stack, server = served
    reference, comparison, truth = pair_files
    made = subprocess.run(
        [sys.executable, "-m", "backend.cli", "token", "create", "--role", "admin"],
        env=stack.env, cwd=ROOT, capture_output=True, text=True, timeout=120, check=True,
    )  # fmt: skip
    admin = made.stdout.strip().splitlines()[-1]
    with httpx.Client(base_url=server.base, timeout=60) as http:
        mover = http.post("/api/v1/tokens", headers=auth(admin), json={"role": "mover"}).json()
        op = http.post("/api/v1/tokens", headers=auth(admin), json={"role": "operator"}).json()
        tube = http.post("/api/v1/tubes", headers=auth(admin), json={"name": "e2e"}).json()
        seg = http.post(
            f"/api/v1/tubes/{tube['id']}/segments",
            headers=auth(admin),
            json={"name": "S01", "chainage_start_m": 0.0, "chainage_end_m": 10.0},
        ).json()
        answers = []
        for path, kind in ((reference, "reference"), (comparison, "comparison")):
            with path.open("rb") as f:
                r = http.post(
                    f"/api/v1/segments/{seg['id']}/scans",
                    headers=auth(mover["token"]),
                    files={"file": (path.name, f)},
                    data={"kind": kind},
                )
            assert r.status_code == 201, r.text
            answers.append(r.json())
        assert answers[1]["comparison_queued"], answers[1]
        job = wait_for_comparison(http, op["token"], answers[1]["comparison"]["id"], 300)
        assert job["status"] == "done", (job["error"], server.log_tail())
        stored = http.get(
            f"/api/v1/comparisons/{job['id']}/anomalies", headers=auth(op["token"])
        ).json()["data"]
        viewer = http.get(f"/api/v1/comparisons/{job['id']}/viewer.npz", headers=auth(op["token"]))
    assert viewer.status_code == 200
    arrays = npz_arrays(viewer.content)
    assert arrays["reference_points"].shape == (truth["n_points"]["reference"], 3)

    # Every change of the simulator's truth is reported, with its kind, where it happened.
    for change in truth["changes"]:
        boxes = [b for b in (change["aabb_before_m"], change["aabb_after_m"]) if b]
        found = [a for a in stored if any(_near(a["centroid"], b, 0.15) for b in boxes)]
        assert change["kind"] in [a["kind"] for a in found], (change["object"], stored)
    # The service stores what the core finds on the same files, no more, no less.
    core = compare(read_point_cloud(reference), read_point_cloud(comparison))
    assert sorted(a["kind"] for a in stored) == sorted(a.kind for a in core.anomalies)
    assert server.stop() == 0


def test_run_demo_drives_the_stack_like_make_demo(
    tmp_path: Path, pair_files: tuple[Path, Path, dict]
) -> None:
    from apps.demo_stack import run_demo

    reference, comparison, truth = pair_files
    with make_stack("embedded", tmp_path / "unused", migrated=False) as stack:
        import os

        saved = {k: os.environ.get(k) for k in ("DATABASE_URL", "REDIS_URL")}
        os.environ.pop("DATABASE_URL", None)
        os.environ.pop("REDIS_URL", None)
        os.environ["TUBEWATCH_QUEUE_NAME"] = stack.settings.queue_name
        try:
            result = run_demo(
                tmp_path / "demo",
                free_port(),
                reference=reference,
                comparison=comparison,
                quiet=True,
            )
        finally:
            os.environ.pop("TUBEWATCH_QUEUE_NAME", None)
            for k, v in saved.items():
                if v is not None:
                    os.environ[k] = v
    assert result["comparison"]["status"] == "done", result["comparison"]
    tool_box = next(c for c in truth["changes"] if c["object"] == "dropped_tool")["aabb_after_m"]
    assert any(
        a["kind"] == "appeared" and _near(a["centroid"], tool_box, 0.1) for a in result["anomalies"]
    ), result["anomalies"]
    assert result["docs_url"].endswith("/docs") and "server_pid" not in result
    with pytest.raises(httpx.HTTPError):  # stopped again, as asked
        httpx.get(f"{result['api_url']}/api/v1/health", timeout=2)
