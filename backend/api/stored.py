"""A stored file as an HTTP answer: the file itself from the local store (ranges, sendfile), or
the object's body streamed in chunks from S3 (never read whole into memory)."""

from __future__ import annotations

from collections.abc import Iterator
from urllib.parse import quote

from fastapi.responses import FileResponse, Response, StreamingResponse

from backend.core.context import ServiceContext
from backend.core.storage import StoredFileMissingError, StoredStream
from backend.services.comparisons import missing


def stored_file_response(
    ctx: ServiceContext,
    relative: str,
    what: str,
    *,
    media_type: str,
    filename: str | None = None,
    headers: dict[str, str] | None = None,
) -> Response:
    """The stored file ``relative``; 404 naming ``what`` when it has gone from the store."""
    headers = dict(headers or {})
    try:
        local = ctx.storage.local_path(relative)
        if local is not None:
            return FileResponse(local, media_type=media_type, filename=filename, headers=headers)
        stream = ctx.storage.open_stream(relative)
    except StoredFileMissingError as exc:
        raise missing(what) from exc
    headers["content-length"] = str(stream.size_bytes)
    if filename is not None:
        headers["content-disposition"] = _attachment(filename)
    return StreamingResponse(_chunks(stream), media_type=media_type, headers=headers)


def _chunks(stream: StoredStream) -> Iterator[bytes]:
    try:
        yield from stream.chunks
    finally:
        stream.close()  # also when the client went away mid-answer


def _attachment(filename: str) -> str:
    """Content-Disposition as FileResponse writes it (RFC 6266, UTF-8 names quoted)."""
    quoted = quote(filename)
    if quoted != filename:
        return f"attachment; filename*=utf-8''{quoted}"
    return f'attachment; filename="{filename}"'
