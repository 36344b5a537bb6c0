"""What `pip install tubewatch[mover]` must carry: the mover client runs without the server's,
worker's, viewer's or the core method's packages, and its modules are Python 3.10 code (ROS 2
Humble runs 3.10, Jazzy 3.12; only 3.11 runs here, so ruff's and vermin's py310 checks stand in).
"""

from __future__ import annotations

import json
import subprocess
import sys
import tomllib
from pathlib import Path

from tests.conftest import ROOT

# Packages a mover's computer does not get: the server, worker and viewer extras and the core
# method's engines (the `core` extra).
NOT_ON_A_MOVER = (
    "fastapi", "starlette", "uvicorn", "sqlalchemy", "alembic", "psycopg", "celery", "kombu",
    "redis", "viser", "reportlab", "pydantic_settings", "prometheus_client", "open3d", "laspy",
    "matplotlib", "pye57", "lzf",
)  # fmt: skip

_PROBE = """
import importlib.abc, json, sys
BLOCKED = set(sys.argv[1].split(","))
class Refuse(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ModuleNotFoundError(f"No module named {name!r} (not in tubewatch[mover])")
        return None
sys.meta_path.insert(0, Refuse())
from apps.cli import main
import apps.mover, tubewatch.io.rosbag
parser = apps.mover.build_mover_parser()
args = parser.parse_args(["--server", "http://127.0.0.1:1", "--tube", "1", "--rosbag", "x.bag"])
mine = sorted(
    m.__file__ for n, m in list(sys.modules.items())
    if n.split(".")[0] in {"apps", "tubewatch", "backend", "worker", "frontend"} and m.__file__
)
print(json.dumps({"modules": mine, "third": sorted({n.split(".")[0] for n in sys.modules})}))
"""


def _mover_modules() -> list[str]:
    out = subprocess.run(
        [sys.executable, "-c", _PROBE, ",".join(NOT_ON_A_MOVER)],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout)
    assert not set(report["third"]) & set(NOT_ON_A_MOVER)
    return list(report["modules"])


def test_the_mover_client_imports_without_the_server_packages() -> None:
    modules = _mover_modules()
    names = {str(Path(m).relative_to(ROOT)) for m in modules}
    assert "apps/mover.py" in names and "tubewatch/scan/protocol.py" in names
    assert not any(n.startswith(("backend/", "worker/", "frontend/")) for n in names), names


def test_the_mover_extra_declares_what_the_client_imports() -> None:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert project["requires-python"] == ">=3.10,<3.13"
    declared = " ".join(project["dependencies"] + project["optional-dependencies"]["mover"])
    for dist in ("numpy", "scipy", "pydantic", "tqdm", "websockets>=13", "httpx", "rosbags"):
        assert dist in declared, dist
    for dist in NOT_ON_A_MOVER:
        assert dist.replace("_", "-") not in declared, dist


def test_the_mover_modules_are_python_3_10_code() -> None:
    modules = _mover_modules()
    ruff = subprocess.run(
        [sys.executable, "-m", "ruff", "check", "--target-version", "py310", "--no-cache",
         "--select", "E9,F,UP", *modules],
        cwd=ROOT, capture_output=True, text=True,
    )  # fmt: skip
    assert ruff.returncode == 0, ruff.stdout + ruff.stderr
    # Ruff reads syntax; vermin also knows the standard library's versions (datetime.UTC,
    # tomllib, enum.StrEnum... are 3.11).
    vermin = subprocess.run(
        [str(Path(sys.executable).parent / "vermin"), "--no-tips", "--violations",
         "--eval-annotations", "--target=3.10-", "--backport", "typing_extensions", *modules],
        cwd=ROOT, capture_output=True, text=True,
    )  # fmt: skip
    assert vermin.returncode == 0, vermin.stdout + vermin.stderr
