"""What every ``tubewatch`` command shares: exit codes, ``--json``, help with defaults, the
progress bar, the version.

Exit codes: 0 done; 1 anomalies found (only with ``--fail-on-anomaly``); 2 usage (a bad
option, argparse's own code); 3 bad input (a file that cannot be read or is malformed); 4 not
finished (a server refused, the link stayed down, a run stored nothing).

``--json`` prints the command's result as one JSON document on standard output and nothing else
there (progress and messages go to standard error); ``--json-out FILE`` writes it to FILE.
``compare`` keeps its old spelling ``--json FILE`` for ``--json-out FILE``.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from enum import IntEnum
from pathlib import Path
from typing import Any

from tubewatch.scan.types import ProgressFn


class Exit(IntEnum):
    OK = 0
    ANOMALIES = 1
    USAGE = 2
    BAD_INPUT = 3
    NOT_FINISHED = 4


EXIT_CODES_HELP = (
    "exit codes: 0 done, 1 anomalies found (with --fail-on-anomaly), 2 usage, 3 bad input, "
    "4 not finished (server, link, nothing stored)"
)


def version_text() -> str:
    import tubewatch

    return f"tubewatch {tubewatch.__version__}"


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Help that shows each option's default, where it has a meaningful one."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        if action.default in (None, False, "", argparse.SUPPRESS) or action.default == []:
            return text
        # Help that already says its default (e.g. one read from the environment, perhaps a
        # secret) is left as it is.
        if "default" in text.lower() or not action.option_strings:
            return text
        return f"{text} (default: %(default)s)" if text else "default: %(default)s"


def add_json_options(p: argparse.ArgumentParser, *, legacy_file: bool = False) -> None:
    """``--json`` (to stdout) and ``--json-out FILE``; ``legacy_file``: ``--json FILE`` too."""
    if legacy_file:
        p.add_argument(
            "--json",
            nargs="?",
            const="-",
            default=None,
            metavar="FILE",
            help="print the result as JSON on stdout; with FILE (the old spelling of "
            "--json-out FILE) write it there instead",
        )
    else:
        p.add_argument(
            "--json",
            action="store_const",
            const="-",
            default=None,
            help="print the result as JSON on stdout (and nothing else there)",
        )
    p.add_argument("--json-out", metavar="FILE", help="write the result as JSON to FILE")


def json_targets(args: argparse.Namespace) -> list[str]:
    """Where the JSON goes: "-" for stdout, else file names (both may be asked for)."""
    targets = [t for t in (getattr(args, "json", None), getattr(args, "json_out", None)) if t]
    return list(dict.fromkeys(targets))


def emit_json(data: Any, targets: list[str]) -> None:
    text = json.dumps(data, indent=1)
    for target in targets:
        if target == "-":
            print(text)
        else:
            Path(target).write_text(text + "\n")


def fail(command: str, message: str, code: Exit) -> int:
    """Say what went wrong on stderr, prefixed with the command, and return ``code``."""
    print(f"tubewatch {command}: {message}", file=sys.stderr)
    return int(code)


@contextmanager
def progress_bar(desc: str, enabled: bool = True) -> Iterator[ProgressFn]:
    """A tqdm bar with elapsed time and ETA, driven by ``on_progress(fraction, stage)``
    callbacks (to stderr); the stage shows after the times."""
    from tqdm import tqdm

    bar = tqdm(
        total=1000,
        desc=desc,
        disable=not enabled,
        file=sys.stderr,
        bar_format="{desc}: {percentage:3.0f}%|{bar}| {elapsed}<{remaining}{postfix}",
    )

    def update(fraction: float, stage: str) -> None:
        target = int(round(1000 * min(max(fraction, 0.0), 1.0)))
        if target > bar.n:
            bar.update(target - bar.n)
        bar.set_postfix_str(stage, refresh=False)

    try:
        yield update
    finally:
        bar.close()
