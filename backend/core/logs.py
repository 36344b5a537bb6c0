"""Logs of the API and the worker: one line per record, JSON or text, each naming the request
and the comparison job it belongs to.

The ids live in context variables: the API's request middleware sets ``request_id`` for the
request's task (FastAPI's thread pool copies it into sync routes), the comparison task sets
``job_id`` and the ``request_id`` that queued it (sent as a message header, ``REQUEST_ID_HEADER``).
A filter on the handler copies both onto every record, so loggers need nothing special.
``TUBEWATCH_LOG_FORMAT=json|text`` picks the formatter.
"""

from __future__ import annotations

import contextlib
import json
import logging
import re
import sys
import uuid
from collections.abc import Iterator
from contextvars import ContextVar
from datetime import UTC, datetime
from typing import Any, Literal

REQUEST_ID_HEADER = "X-Request-ID"
"""Incoming (honoured when sane) and outgoing on every API answer; the task header too."""
REQUEST_ID_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9._:-]{0,127}")
"""What a caller's request id may be: 1-128 characters that cannot break a log line or header."""

request_id: ContextVar[str | None] = ContextVar("tubewatch_request_id", default=None)
job_id: ContextVar[int | None] = ContextVar("tubewatch_job_id", default=None)

LogFormat = Literal["json", "text"]
TEXT_FORMAT = "%(asctime)s %(levelname)s %(name)s [req=%(request_id)s job=%(job_id)s] %(message)s"
_STANDARD = frozenset(logging.makeLogRecord({}).__dict__) | {"message", "asctime", "taskName"}
_DROPPED = frozenset({"color_message"})
"""uvicorn's copy of its message with terminal colour codes."""
_HANDLER_MARK = "_tubewatch_handler"


def new_request_id(incoming: str | None = None) -> str:
    """``incoming`` if it is a sane id, else a fresh one (32 hex digits)."""
    if incoming and REQUEST_ID_PATTERN.fullmatch(incoming):
        return incoming
    return uuid.uuid4().hex


@contextlib.contextmanager
def log_context(*, request: str | None = None, job: int | None = None) -> Iterator[None]:
    """Within the block, log records carry these ids (the others keep their values)."""
    request_token = request_id.set(request) if request is not None else None
    job_token = job_id.set(job) if job is not None else None
    try:
        yield
    finally:
        if job_token is not None:
            job_id.reset(job_token)
        if request_token is not None:
            request_id.reset(request_token)


class ContextFilter(logging.Filter):
    """Puts ``request_id`` and ``job_id`` on every record (``None`` outside a request or job)."""

    def filter(self, record: logging.LogRecord) -> bool:
        if getattr(record, "request_id", None) is None:
            record.request_id = request_id.get()
        if getattr(record, "job_id", None) is None:
            record.job_id = job_id.get()
        return True


class JsonFormatter(logging.Formatter):
    """One JSON object per line: ``ts`` (UTC, ISO 8601), ``level``, ``logger``, ``message``,
    ``request_id``, ``job_id``, any ``extra=`` fields, and ``exc`` with the traceback."""

    def format(self, record: logging.LogRecord) -> str:
        line: dict[str, Any] = {
            "ts": datetime.fromtimestamp(record.created, UTC).isoformat(timespec="milliseconds"),
            "level": record.levelname,
            "logger": record.name,
            "message": record.getMessage(),
        }
        for key, value in record.__dict__.items():
            if key not in _STANDARD and key not in _DROPPED and not key.startswith("_"):
                line[key] = value
        if record.exc_info:
            line["exc"] = self.formatException(record.exc_info)
        return json.dumps(line, default=str, ensure_ascii=False)


def make_handler(fmt: LogFormat, stream: Any = None) -> logging.Handler:
    handler = logging.StreamHandler(stream or sys.stderr)
    handler.setFormatter(JsonFormatter() if fmt == "json" else logging.Formatter(TEXT_FORMAT))
    handler.addFilter(ContextFilter())
    setattr(handler, _HANDLER_MARK, True)
    return handler


def configure_logging(fmt: LogFormat, level: str = "INFO") -> None:
    """The root logger writes to standard error in ``fmt``; uvicorn's and Celery's loggers
    propagate to it. Idempotent: a second call replaces the handler it installed."""
    root = logging.getLogger()
    for old in [h for h in root.handlers if getattr(h, _HANDLER_MARK, False)]:
        root.removeHandler(old)
    root.addHandler(make_handler(fmt))
    root.setLevel(level.upper())
    for name in ("uvicorn", "uvicorn.error", "celery"):
        named = logging.getLogger(name)
        named.handlers.clear()
        named.propagate = True
