"""The core stays pure: no service framework, and no import of the layers above it."""

import ast
import subprocess
import sys
from pathlib import Path

FORBIDDEN = ("fastapi", "sqlalchemy", "celery", "viser", "redis", "kombu", "starlette")
LAYERS_ABOVE = ("apps", "backend", "worker", "frontend", "benchmarks", "tests")
CORE = Path(__file__).resolve().parents[2] / "tubewatch"


def test_core_imports_no_service_framework() -> None:
    code = (
        "import importlib, pkgutil, sys, tubewatch\n"
        "for m in pkgutil.walk_packages(tubewatch.__path__, 'tubewatch.'):\n"
        "    importlib.import_module(m.name)\n"
        f"bad = [n for n in {FORBIDDEN!r} if n in sys.modules]\n"
        "print(','.join(bad))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "", f"core imported {out.stdout.strip()}"


def test_core_never_imports_the_layers_above_not_even_lazily() -> None:
    offenders = []
    for path in sorted(CORE.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names = [node.module]
            for name in names:
                if name.split(".")[0] in LAYERS_ABOVE + FORBIDDEN:
                    offenders.append(f"{path.relative_to(CORE.parent)}:{node.lineno} {name}")
    assert offenders == [], "the core imports upward: " + "; ".join(offenders)
