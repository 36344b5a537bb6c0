"""The core stays pure: importing every tubewatch module pulls in no service framework."""

import subprocess
import sys

FORBIDDEN = ("fastapi", "sqlalchemy", "celery", "viser", "redis", "kombu", "starlette")


def test_core_imports_no_service_framework() -> None:
    code = (
        "import importlib, pkgutil, sys, tubewatch\n"
        "for m in pkgutil.walk_packages(tubewatch.__path__, 'tubewatch.'):\n"
        "    if m.name != 'tubewatch.cli':\n"
        "        importlib.import_module(m.name)\n"
        f"bad = [n for n in {FORBIDDEN!r} if n in sys.modules]\n"
        "print(','.join(bad))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "", f"core imported {out.stdout.strip()}"
