"""Uploads: the multipart body streamed to a temp file, and the scan form's fields parsed.

Starlette's ``request.form()`` would receive the whole body before the route can check its
size; here the limit is enforced while the bytes arrive, and nothing but a temp file under
the store's tmp folder is written until the scan has been validated. ``parse_scan_form`` turns
the form's text fields into a typed :class:`backend.services.scans.ScanMeta`.
"""

from __future__ import annotations

import asyncio
import errno
import hashlib
import json
import time
from collections.abc import AsyncIterator
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import IO, TYPE_CHECKING

from python_multipart.exceptions import FormParserError
from python_multipart.multipart import MultipartParser, parse_options_header
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool
from starlette.requests import ClientDisconnect, Request

from backend.core.context import ServiceContext
from backend.core.errors import ServiceError
from backend.core.settings import Settings
from backend.core.storage import Storage
from backend.models import ApiToken, Segment
from backend.services.movers import mover_geometry
from backend.services.scanfiles import (
    SUPPORTED_SUFFIXES,
    ScanFileError,
    check_suffix,
    inspect_scan,
)
from backend.services.scans import AddedScan, ScanFile, ScanMeta, UploadKind, add_scan

if TYPE_CHECKING:
    from python_multipart.multipart import MultipartCallbacks

MAX_FIELD_BYTES = 64 * 1024
MAX_FIELDS = 32
BUFFER_BYTES = 1024 * 1024
MAX_FILENAME_CHARS = 255
KNOWN_SUFFIXES = (*SUPPORTED_SUFFIXES, ".bag", ".mcap", ".db3")
"""Suffixes a temp file may carry (the readers go by it); any other upload is refused later,
by name, and its temp file has none: a file name never becomes part of a path."""


def disk_full(exc: OSError) -> ServiceError:
    """The answer when the data directory's file system is full (or over quota)."""
    return ServiceError(
        507,
        "the server's data directory is full: nothing was stored; try again when space "
        "has been freed",
        problem="storage-full",
    )


def is_disk_full(exc: BaseException) -> bool:
    return isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG)


def sweep_temp_files(storage: Storage, max_age_s: float) -> int:
    """Remove temp files not touched for ``max_age_s`` (a process killed mid-upload leaves its
    temp file; a live upload writes to its own all the time). Returns how many went."""
    cutoff = time.time() - max_age_s
    removed = 0
    for path in storage.tmp_dir.iterdir():
        try:
            if path.is_file() and path.stat().st_mtime < cutoff:
                path.unlink()
                removed += 1
        except FileNotFoundError:  # another process swept it first
            continue
    return removed


def upload_filename(raw: bytes) -> str:
    """The base name of an upload's file name; 422 for control characters or bad UTF-8."""
    try:
        name = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ServiceError(422, "the file name is not valid UTF-8", problem="bad-filename") from exc
    if any(ord(c) < 32 or ord(c) == 127 for c in name):
        raise ServiceError(
            422,
            "the file name holds control characters (NUL, newline, ...)",
            problem="bad-filename",
        )
    name = Path(name.replace("\\", "/")).name
    if len(name) > MAX_FILENAME_CHARS:
        raise ServiceError(
            422,
            f"the file name is longer than {MAX_FILENAME_CHARS} characters",
            problem="bad-filename",
        )
    return name


def temp_suffix(filename: str) -> str:
    suffix = Path(filename).suffix.lower()
    return suffix if suffix in KNOWN_SUFFIXES else ""


async def timed_chunks(request: Request, settings: Settings) -> AsyncIterator[bytes]:
    """The request body's chunks, refused with 408 when the client sends too slowly.

    After ``body_grace_s`` of waiting the body must have come at ``body_min_bytes_per_s`` on
    average, and no wait for the next chunk may pass ``body_idle_timeout_s``: a client
    trickling a few bytes at a time cannot hold a connection (and a temp file) open for ever.
    Only the time spent waiting for the client counts: a server busy with many uploads at once
    reads each of them more slowly, and that is not the client's fault.
    """
    chunks = request.stream().__aiter__()
    waited = 0.0
    received = 0
    while True:
        allowed = settings.body_grace_s + received / settings.body_min_bytes_per_s - waited
        wait = min(allowed, settings.body_idle_timeout_s)
        if wait <= 0:
            raise _too_slow(settings)
        started = time.monotonic()
        try:
            chunk = await asyncio.wait_for(chunks.__anext__(), wait)
        except StopAsyncIteration:
            return
        except TimeoutError as exc:
            raise _too_slow(settings) from exc
        finally:
            waited += time.monotonic() - started
        received += len(chunk)
        yield chunk


def _too_slow(settings: Settings) -> ServiceError:
    return ServiceError(
        408,
        "the request body came too slowly: after the first "
        f"{settings.body_grace_s:g} s it must arrive at {settings.body_min_bytes_per_s:g} "
        f"bytes/s or more, with no pause over {settings.body_idle_timeout_s:g} s",
        problem="body-too-slow",
        headers={"Connection": "close"},
    )


@dataclass
class ReceivedUpload:
    """The form fields and the temp file of one upload (the caller removes ``temp_path``)."""

    fields: dict[str, str] = field(default_factory=dict)
    temp_path: Path | None = None
    filename: str = ""
    size_bytes: int = 0
    sha256: str = ""


class _StreamingForm:
    """python-multipart callbacks: small fields kept in memory, the file part sent to disk."""

    def __init__(self, storage: Storage, file_field: str, max_file_bytes: int) -> None:
        self.storage = storage
        self.file_field = file_field
        self.max_file_bytes = max_file_bytes
        self.result = ReceivedUpload()
        self.finished = False
        self._header_field = b""
        self._header_value = b""
        self._headers: dict[bytes, bytes] = {}
        self._name = ""
        self._is_file = False
        self._value = bytearray()
        self._file: IO[bytes] | None = None
        self._digest = hashlib.sha256()

    def callbacks(self) -> MultipartCallbacks:
        return {
            "on_part_begin": self._part_begin,
            "on_header_field": self._header_field_data,
            "on_header_value": self._header_value_data,
            "on_header_end": self._header_end,
            "on_headers_finished": self._headers_finished,
            "on_part_data": self._part_data,
            "on_part_end": self._part_end,
            "on_end": self._end,
        }

    def _part_begin(self) -> None:
        self._headers = {}
        self._value = bytearray()
        self._is_file = False

    def _header_field_data(self, data: bytes, start: int, end: int) -> None:
        self._header_field += data[start:end]

    def _header_value_data(self, data: bytes, start: int, end: int) -> None:
        self._header_value += data[start:end]

    def _header_end(self) -> None:
        self._headers[self._header_field.lower()] = self._header_value
        self._header_field = b""
        self._header_value = b""

    def _headers_finished(self) -> None:
        disposition, options = parse_options_header(self._headers.get(b"content-disposition"))
        if disposition != b"form-data" or b"name" not in options:
            raise ServiceError(422, "malformed multipart body: a part has no form-data name")
        self._name = options[b"name"].decode("utf-8", "replace")
        if self._name == self.file_field:
            if self._file is not None:
                raise ServiceError(422, f"more than one {self.file_field!r} part in the upload")
            self._is_file = True
            self.result.filename = upload_filename(options.get(b"filename", b""))
            self.result.temp_path = self.storage.temp_path(temp_suffix(self.result.filename))
            self._file = self.result.temp_path.open("wb")
        elif len(self.result.fields) >= MAX_FIELDS:
            raise ServiceError(422, f"too many form fields (at most {MAX_FIELDS})")

    def _part_data(self, data: bytes, start: int, end: int) -> None:
        chunk = data[start:end]
        if self._is_file:
            assert self._file is not None
            self.result.size_bytes += len(chunk)
            if self.result.size_bytes > self.max_file_bytes:
                raise ServiceError(413, _too_large(self.max_file_bytes), problem="too-large")
            self._digest.update(chunk)
            self._file.write(chunk)
        else:
            self._value += chunk
            if len(self._value) > MAX_FIELD_BYTES:
                raise ServiceError(
                    422, f"form field {self._name!r} exceeds {MAX_FIELD_BYTES} bytes"
                )

    def _part_end(self) -> None:
        if self._is_file:
            assert self._file is not None
            self._file.close()
            self.result.sha256 = self._digest.hexdigest()
        else:
            self.result.fields[self._name] = self._value.decode("utf-8", "replace")

    def _end(self) -> None:
        self.finished = True

    def close(self) -> None:
        if self._file is not None and not self._file.closed:
            self._file.close()


def _too_large(limit: int) -> str:
    return f"the file is too large: the limit is {limit} bytes ({limit / 1e6:.1f} MB)"


async def receive_upload(
    request: Request, storage: Storage, settings: Settings, *, file_field: str = "file"
) -> ReceivedUpload:
    """Stream a multipart/form-data body to a temp file (removed again on any error)."""
    max_file_bytes = settings.max_upload_bytes
    content_type, params = parse_options_header(request.headers.get("content-type"))
    if content_type != b"multipart/form-data":
        raise ServiceError(
            415,
            "expected a multipart/form-data body with a 'file' part and a 'kind' field",
            problem="unsupported-media-type",
        )
    if b"boundary" not in params:
        raise ServiceError(422, "malformed multipart body: the content type names no boundary")
    declared = request.headers.get("content-length")
    if declared and declared.isdigit() and int(declared) > max_file_bytes + MAX_FIELDS * 4096:
        raise ServiceError(413, _too_large(max_file_bytes), problem="too-large")

    form = _StreamingForm(storage, file_field, max_file_bytes)
    try:
        parser = MultipartParser(params[b"boundary"], form.callbacks())
    except (FormParserError, ValueError) as exc:
        raise ServiceError(422, f"malformed multipart body: {exc}") from exc
    buffer = bytearray()
    try:
        try:
            async for chunk in timed_chunks(request, settings):
                buffer += chunk
                if len(buffer) >= BUFFER_BYTES:
                    # Parsing, hashing and writing happen off the event loop.
                    await run_in_threadpool(parser.write, bytes(buffer))
                    buffer.clear()
            if buffer:
                await run_in_threadpool(parser.write, bytes(buffer))
            parser.finalize()
        except ClientDisconnect as exc:
            raise ServiceError(400, "the client disconnected before the upload finished") from exc
        except FormParserError as exc:
            raise ServiceError(422, f"malformed multipart body: {str(exc)[:200]}") from exc
        except OSError as exc:
            if is_disk_full(exc):
                raise disk_full(exc) from exc
            raise
        if not form.finished:
            raise ServiceError(422, "incomplete multipart body: the closing boundary is missing")
        if form.result.temp_path is None:
            raise ServiceError(422, f"no {file_field!r} part in the upload")
        return form.result
    except BaseException:
        form.close()
        if form.result.temp_path is not None:
            form.result.temp_path.unlink(missing_ok=True)
        raise


SCAN_FORM_FIELDS = ("kind", "mover_id", "mover_run_id", "captured_at", "sensor")
UPLOAD_KINDS: tuple[UploadKind, ...] = ("reference", "comparison", "auto")


def parse_scan_form(fields: dict[str, str]) -> ScanMeta:
    """The text fields of a scan upload; 422 naming the first wrong one."""
    unknown = set(fields) - set(SCAN_FORM_FIELDS)
    if unknown:
        raise ServiceError(422, f"unknown form fields: {', '.join(sorted(unknown))}")
    given = fields.get("kind", "auto").strip().lower() or "auto"
    kind = next((k for k in UPLOAD_KINDS if k == given), None)
    if kind is None:
        raise ServiceError(
            422, f"wrong kind {fields['kind']!r}: expected reference, comparison or auto"
        )
    mover_id = None
    if fields.get("mover_id", "").strip():
        text = fields["mover_id"].strip()
        if not text.isdigit() or len(text) > 12:
            raise ServiceError(
                422, f"mover_id {fields['mover_id']!r} is not a mover's id (an integer)"
            )
        mover_id = int(text)
    run_id = fields.get("mover_run_id", "").strip() or None
    if run_id is not None and len(run_id) > 200:
        raise ServiceError(422, "mover_run_id is longer than 200 characters")
    captured_at = None
    if fields.get("captured_at", "").strip():
        try:
            captured_at = datetime.fromisoformat(fields["captured_at"].strip())
        except ValueError as exc:
            raise ServiceError(
                422, f"captured_at {fields['captured_at']!r} is not an ISO 8601 datetime"
            ) from exc
        # A time without zone is taken as UTC, the zone the mover's clock is set to.
        captured_at = captured_at.replace(tzinfo=UTC) if captured_at.tzinfo is None else captured_at
    sensor: dict[str, object] = {}
    if fields.get("sensor", "").strip():
        try:
            parsed = json.loads(fields["sensor"])
        except json.JSONDecodeError as exc:
            raise ServiceError(422, f"sensor is not valid JSON: {exc}") from exc
        if not isinstance(parsed, dict):
            raise ServiceError(422, "sensor must be a JSON object")
        sensor = parsed
    return ScanMeta(
        kind=kind, mover_run_id=run_id, captured_at=captured_at, sensor=sensor, mover_id=mover_id
    )


def ingest_upload(
    ctx: ServiceContext, session: Session, segment: Segment, upload: ReceivedUpload, token: ApiToken
) -> AddedScan:
    """Parse the form, read the file strictly, then :func:`add_scan` it. Nothing is stored when
    this raises. Runs in a worker thread (it reads the whole file)."""
    assert upload.temp_path is not None
    meta = parse_scan_form(upload.fields)
    if meta.mover_id is not None:
        meta = replace(meta, geometry=mover_geometry(session, meta.mover_id))
    try:
        check_suffix(upload.filename)
        if upload.size_bytes == 0:
            raise ScanFileError("the file is empty (0 bytes)")
        info = inspect_scan(upload.temp_path)
    except ScanFileError as exc:
        raise ServiceError(422, str(exc), problem="bad-scan-file") from exc
    file = ScanFile(upload.temp_path, upload.filename, upload.sha256, upload.size_bytes, info)
    try:
        return add_scan(ctx, session, segment, file, meta, token)
    except OSError as exc:
        if is_disk_full(exc):
            raise disk_full(exc) from exc
        raise
