"""The package as a user installs it: the wheel built from this checkout, installed with the
pinned versions of requirements.lock into a fresh virtualenv in a temporary folder outside the
checkout, then ``tubewatch migrate``, ``token create`` and ``serve`` from there and one
comparison over HTTP. Nothing of the checkout is on that interpreter's path.

Marked ``install`` (about two minutes; the wheels of requirements.lock are kept in a wheelhouse
outside the checkout, ``TUBEWATCH_WHEELHOUSE`` or ``~/.cache/tubewatch/wheelhouse``, so later
runs install without downloading).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx
import numpy as np
import pytest

from tests.backend.stack import ROOT, auth, free_port, wait_for_comparison

pytestmark = [pytest.mark.slow, pytest.mark.install]

LOCK = ROOT / "requirements.lock"


def _say(message: str) -> None:
    print(f"[wheel-install] {message}", flush=True)


def _run(cmd: list[str], **kwargs: object) -> subprocess.CompletedProcess[str]:
    started = time.monotonic()
    out = subprocess.run(cmd, capture_output=True, text=True, **kwargs)  # type: ignore[call-overload]
    assert out.returncode == 0, f"{cmd}\n{out.stdout[-3000:]}\n{out.stderr[-3000:]}"
    _say(f"{' '.join(Path(c).name if '/' in c else c for c in cmd[:4])} ... "
         f"({time.monotonic() - started:.1f} s)")  # fmt: skip
    return out


def _wheelhouse() -> Path:
    default = Path.home() / ".cache" / "tubewatch" / "wheelhouse"
    house = Path(os.environ.get("TUBEWATCH_WHEELHOUSE", default))
    house.mkdir(parents=True, exist_ok=True)
    return house


def _user_env() -> dict[str, str]:
    """The environment of a user's shell: no test settings, no checkout on the path."""
    drop = ("TUBEWATCH_", "DATABASE_URL", "REDIS_URL", "PYTHONPATH", "VIRTUAL_ENV")
    return {k: v for k, v in os.environ.items() if not k.startswith(drop)}


@dataclass
class Installed:
    venv: Path
    home: Path  # the user's working folder, outside the checkout

    def bin(self, name: str) -> str:
        return str(self.venv / "bin" / name)

    def run(self, *args: str) -> subprocess.CompletedProcess[str]:
        return _run([self.bin("tubewatch"), *args], cwd=self.home, env=_user_env(), timeout=300)


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> Installed:
    root = tmp_path_factory.mktemp("wheel-install")
    assert not root.resolve().is_relative_to(ROOT), "the install must be outside the checkout"
    started = time.monotonic()
    dist = root / "dist"
    _run([sys.executable, "-m", "build", "--wheel", "--outdir", str(dist), str(ROOT)], timeout=300)
    (wheel,) = dist.glob("tubewatch-*.whl")
    house = _wheelhouse()
    _run(
        [sys.executable, "-m", "pip", "download", "-q", "--no-deps", "-r", str(LOCK),
         "-d", str(house)],
        timeout=900,
    )  # fmt: skip
    # A pinned package published as source only is built once, into the wheelhouse.
    for sdist in house.glob("*.tar.gz"):
        name = sdist.name.removesuffix(".tar.gz").rsplit("-", 1)[0].replace("-", "_").lower()
        if not [w for w in house.glob("*.whl") if w.name.lower().startswith(name + "-")]:
            _run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(house),
                  str(sdist)], timeout=600)  # fmt: skip
    venv = root / "venv"
    _run([sys.executable, "-m", "venv", str(venv)], timeout=120)
    _run(
        [str(venv / "bin" / "pip"), "install", "-q", "--no-index", "--only-binary", ":all:",
         "--find-links", str(house), "-c", str(LOCK), f"{wheel}[server]"],
        timeout=900, env=_user_env(),
    )  # fmt: skip
    home = root / "home"
    home.mkdir()
    _say(f"built and installed in {time.monotonic() - started:.0f} s")
    return Installed(venv, home)


def test_the_installed_package_is_the_wheel_not_the_checkout(installed: Installed) -> None:
    out = _run(
        [installed.bin("python"), "-c",
         "import json, backend, migrations, frontend, tubewatch; print(json.dumps("
         "[m.__file__ for m in (backend, migrations, frontend, tubewatch)]))"],
        cwd=installed.home, env=_user_env(),
    )  # fmt: skip
    for path in json.loads(out.stdout):
        assert Path(path).resolve().is_relative_to(installed.venv.resolve()), path
    # No alembic.ini anywhere: the config is built in code from the migrations package.
    assert not list(installed.venv.rglob("alembic.ini"))


@dataclass
class Serving:
    base: str
    viewer_port: int
    admin: str
    log: Path
    process: subprocess.Popen[bytes]

    def tail(self) -> str:
        text = self.log.read_text(errors="replace") if self.log.exists() else ""
        return "\n".join(text.splitlines()[-60:])


@pytest.fixture(scope="module")
def serving(installed: Installed) -> Iterator[Serving]:
    migrated = installed.run("migrate", "--data-dir", "data")
    assert "migrated to head" in migrated.stdout
    admin = installed.run("token", "create", "--role", "admin", "--data-dir", "data")
    token = admin.stdout.strip().splitlines()[-1]
    assert token.startswith("tw_")
    port, viewer_port = free_port(), free_port()
    log = installed.home / "serve.log"
    env = {**_user_env(), "TUBEWATCH_VIEWER_PORT": str(viewer_port)}
    with log.open("ab") as out:
        process = subprocess.Popen(
            [installed.bin("tubewatch"), "serve", "--port", str(port), "--data-dir", "data"],
            cwd=installed.home, env=env, stdout=out, stderr=subprocess.STDOUT,
        )  # fmt: skip
    served = Serving(f"http://127.0.0.1:{port}", viewer_port, token, log, process)
    try:
        deadline = time.monotonic() + 120
        while True:
            assert process.poll() is None, served.tail()
            try:
                # The worker count is an admin's detail.
                health = httpx.get(
                    f"{served.base}/api/v1/health", headers=auth(token), timeout=2
                ).json()
                if health["status"] == "ok" and health["workers"] >= 1:
                    break
            except (httpx.HTTPError, ValueError, KeyError):
                pass
            assert time.monotonic() < deadline, served.tail()
            time.sleep(0.3)
        _say("tubewatch serve is up: " + " | ".join(served.tail().splitlines()[:4]))
        yield served
    finally:
        if process.poll() is None:
            process.terminate()
            process.wait(60)


def test_serve_from_the_install_runs_a_comparison(installed: Installed, serving: Serving) -> None:
    simulated = installed.run(
        "simulate", "--scene", "corridor", "--length", "4",
        "--change", "move:pillar_15:0,0.1,0", "--out", "sim", "--json",
    )  # fmt: skip
    files = json.loads(simulated.stdout)
    truth = json.loads((installed.home / files["truth"]).read_text())
    with httpx.Client(base_url=serving.base, timeout=60) as http:
        admin = auth(serving.admin)
        mover = http.post("/api/v1/tokens", headers=admin, json={"role": "mover"}).json()
        tube = http.post("/api/v1/tubes", headers=admin, json={"name": "installed"}).json()
        seg = http.post(
            f"/api/v1/tubes/{tube['id']}/segments",
            headers=admin,
            json={"name": "S01", "chainage_start_m": 0.0, "chainage_end_m": 10.0},
        ).json()
        answers = []
        for kind in ("reference", "comparison"):
            with (installed.home / files[kind]).open("rb") as f:
                r = http.post(
                    f"/api/v1/segments/{seg['id']}/scans",
                    headers=auth(mover["token"]),
                    files={"file": (f"{kind}.pcd", f)},
                    data={"kind": kind},
                )
            assert r.status_code == 201, r.text
            answers.append(r.json())
        started = time.monotonic()
        job = wait_for_comparison(http, serving.admin, answers[1]["comparison"]["id"], 300)
        assert job["status"] == "done", (job["error"], serving.tail())
        anomalies = http.get(f"/api/v1/comparisons/{job['id']}/anomalies", headers=admin).json()
    _say(
        f"comparison {job['id']} {job['status']} in {time.monotonic() - started:.1f} s: "
        f"{len(anomalies['data'])} anomalies "
        f"{sorted(a['kind'] for a in anomalies['data'])}"
    )
    # /metrics after the comparison: its stages' durations, and the requests that led to it.
    scrape = httpx.get(f"{serving.base}/metrics", timeout=10)
    assert scrape.status_code == 200 and scrape.headers["content-type"].startswith("text/plain")
    text = scrape.text
    _say("GET /metrics after the comparison:\n" + "\n".join(
        line for line in text.splitlines()
        if line.startswith(("tubewatch_comparison", "tubewatch_http_requests_total"))
    ))  # fmt: skip
    assert 'tubewatch_comparisons{status="done"} 1.0' in text
    stages = dict.fromkeys(job["timings_s"] or {})
    assert stages, job
    for stage in stages:
        assert f'tubewatch_comparison_stage_seconds_count{{stage="{stage}"}} 1.0' in text, stage
    route = "/api/v1/segments/{segment_id}/scans"
    assert (
        f'tubewatch_http_requests_total{{method="POST",route="{route}",status="201"}} 2.0' in text
    )
    # The moved pillar is found where the simulator's truth puts it.
    (change,) = truth["changes"]
    box = change["aabb_after_m"]
    lo, hi = np.asarray(box["min"]) - 0.15, np.asarray(box["max"]) + 0.15
    assert any(
        np.all((np.asarray(a["centroid"]) >= lo) & (np.asarray(a["centroid"]) <= hi))
        for a in anomalies["data"]
    ), anomalies["data"]
