"""Scans, bags and artefacts, content-addressed, behind one interface with two backends.

Every stored file is named by its content: ``<category>/<sha[:2]>/<sha><suffix>`` (categories
``scans``, ``bags`` and ``artefacts``), the same relative name in both backends, and the same
content stored twice is one file or object. A reader sees either nothing or the whole file,
never a torn one.

- :class:`LocalStorage` (the embedded default): files under the data directory, written to
  ``<data_dir>/tmp`` first and moved into place with fsync + rename (one file system).
- :class:`S3Storage`: objects in one bucket of any S3-compatible store (AWS S3, MinIO, Ceph),
  under an optional key prefix, through boto3. Uploads go up from a file on local disk with
  ``upload_file`` (multipart past 8 MiB, read from disk in parts); reads go down with
  ``download_file`` to a local file, or stream in chunks to an HTTP answer (:meth:`open_stream`).
  No object passes through memory whole. An S3 PUT is atomic, so the no-torn-file guarantee
  holds there too; ``head_object`` before the PUT keeps one object per content.

Both keep a local **spool** (the data directory of the process): temp files of uploads and
writers, and the mover runs' journals. A journal is appended and fsync'd before every ACK of
a stream, which object stores cannot do (no append, and one PUT per ACK would put the store's
latency on the mover's link), so journals stay in the spool of the API process that holds
the run (``backend.services.stream``) and only the scans cut from them go to the store. With
S3, the scans, bags and artefacts are shared by every machine; a run's journal is not, so a
mover's reconnect must reach the same API host (or hosts that share ``<data_dir>/runs``).

Readers that need a file (the point-cloud and NPZ readers) take one from :meth:`local_copy`:
the real path for :class:`LocalStorage`; for :class:`S3Storage` a file in a bounded local
cache (``<data_dir>/s3-cache``, least recently used out first). Names are content hashes, so a
cached file never goes stale; each use still asks the store whether the object exists, so a
removed object is missing everywhere at once.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import shutil
import uuid
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path, PurePosixPath
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from backend.core.settings import Settings

HASH_CHUNK = 1024 * 1024
STREAM_CHUNK = 1024 * 1024
"""Bytes per chunk of a streamed read [B]."""
MULTIPART_THRESHOLD = 8 * 1024 * 1024
"""Objects at least this large go up and down in parts [B] (boto3's default, stated)."""


@dataclass(frozen=True)
class StoredFile:
    """A file in the store: ``path`` is its relative name (the same in both backends)."""

    path: str
    sha256: str
    size_bytes: int
    created: bool
    """False when identical content was already stored."""


@dataclass
class StoredStream:
    """An open read of a stored file: its size and its bytes in chunks (close when done)."""

    size_bytes: int
    chunks: Iterator[bytes]
    close: Callable[[], None]


class StorageError(Exception):
    """The store refused or failed an operation; the message names the problem."""


class StoredFileMissingError(StorageError, FileNotFoundError):
    """A relative name that has no file or object in the store."""


class StorageUnavailableError(StorageError):
    """The store cannot be used now: unreachable, bucket missing, credentials refused.

    ``misconfigured`` is True when waiting will not help (no such bucket, credentials refused
    or absent): the API refuses to start then, while a store that is merely unreachable lets
    it start not ready.
    """

    def __init__(self, message: str, *, misconfigured: bool = False) -> None:
        super().__init__(message)
        self.misconfigured = misconfigured


def sha256_of(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as f:
        while chunk := f.read(HASH_CHUNK):
            digest.update(chunk)
    return digest.hexdigest()


def checked_relative(relative: str) -> str:
    """``relative`` as a clean POSIX name inside the store; ValueError if it would leave it."""
    path = PurePosixPath(relative)
    if not relative or "\\" in relative or "\x00" in relative or path.is_absolute():
        raise ValueError(f"stored path {relative!r} leaves the store")
    if any(part in ("..", ".", "") for part in relative.split("/")):
        raise ValueError(f"stored path {relative!r} leaves the store")
    return relative


class Storage(ABC):
    """The file store of one deployment, shared by the API and every worker.

    ``spool`` is this process's local directory (the data directory): temp files live in
    ``spool/tmp`` and mover-run journals in ``spool/runs``, whatever the backend.
    """

    kind: str
    """``local`` or ``s3``: what the health check and the banner name."""

    def __init__(self, spool: Path) -> None:
        self.spool = spool.resolve()
        self.tmp_dir = self.spool / "tmp"
        self.tmp_dir.mkdir(parents=True, exist_ok=True)

    # --- names and temp files (local disk in both backends) ------------------------------

    def relative_for(self, category: str, sha256: str, suffix: str) -> str:
        return f"{category}/{sha256[:2]}/{sha256}{suffix}"

    def temp_path(self, suffix: str = "") -> Path:
        """A fresh name in the spool's tmp folder (the file is not created)."""
        return self.tmp_dir / f"{uuid.uuid4().hex}{suffix}"

    @contextlib.contextmanager
    def temp_file(self, suffix: str = "") -> Iterator[Path]:
        """A temporary path that is removed on exit unless it was moved into the store."""
        path = self.temp_path(suffix)
        try:
            yield path
        finally:
            path.unlink(missing_ok=True)

    def write(self, category: str, suffix: str, writer: Callable[[Path], None]) -> StoredFile:
        """Store what ``writer(temp_path)`` writes (the writer must write exactly that path)."""
        with self.temp_file(suffix) as temp:
            writer(temp)
            if not temp.exists():
                raise RuntimeError(f"writer did not create {temp.name}")
            return self.put(temp, category, suffix)

    # --- the backend's part ----------------------------------------------------------------

    def put(self, temp: Path, category: str, suffix: str, sha256: str | None = None) -> StoredFile:
        """Move a finished temp file into the store under its sha256; the temp file is gone
        afterwards (moved, uploaded or, for content stored already, removed)."""
        sha = sha256 or sha256_of(temp)
        size = temp.stat().st_size
        relative = self.relative_for(category, sha, suffix)
        if self.exists(relative):
            temp.unlink(missing_ok=True)
            return StoredFile(relative, sha, size, created=False)
        self._place(temp, relative, sha)
        return StoredFile(relative, sha, size, created=True)

    @abstractmethod
    def _place(self, temp: Path, relative: str, sha256: str) -> None:
        """Move ``temp`` into the store as ``relative``, which holds nothing yet."""

    @abstractmethod
    def exists(self, relative: str) -> bool: ...

    @abstractmethod
    def local_copy(self, relative: str) -> contextlib.AbstractContextManager[Path]:
        """A local file holding the stored file, valid inside the ``with`` block (do not write
        to it). Raises :class:`StoredFileMissingError` when there is none."""

    @abstractmethod
    def local_path(self, relative: str) -> Path | None:
        """The stored file's own path when the backend is a local directory, else None (an
        HTTP answer then streams it with :meth:`open_stream`)."""

    @abstractmethod
    def open_stream(self, relative: str) -> StoredStream:
        """The stored file's bytes in chunks of :data:`STREAM_CHUNK`, opened now (so a missing
        file raises :class:`StoredFileMissingError` here, not while the answer is sent)."""

    @abstractmethod
    def remove(self, relative: str) -> None:
        """Delete a stored file; nothing happens when it is not there."""

    @abstractmethod
    def files(self, category: str) -> list[str]:
        """Every stored file of a category (relative names, sorted); for checks and tests."""

    @abstractmethod
    def check(self) -> str:
        """``ok (...)`` when the store can be used, else raise
        :class:`StorageUnavailableError` naming the problem (for readiness and start-up)."""


class LocalStorage(Storage):
    """Files under the data directory (``root``, which is also the spool)."""

    kind = "local"

    def __init__(self, root: Path) -> None:
        super().__init__(root)
        self.root = self.spool

    def absolute(self, relative: str) -> Path:
        path = (self.root / checked_relative(relative)).resolve()
        if not path.is_relative_to(self.root):  # a symlink out of the data directory
            raise ValueError(f"stored path {relative!r} leaves the store")
        return path

    def _place(self, temp: Path, relative: str, sha256: str) -> None:
        final = self.absolute(relative)
        final.parent.mkdir(parents=True, exist_ok=True)
        with temp.open("rb") as f:
            os.fsync(f.fileno())
        os.replace(temp, final)
        _fsync_dir(final.parent)

    def exists(self, relative: str) -> bool:
        return self.absolute(relative).is_file()

    def _existing(self, relative: str) -> Path:
        path = self.absolute(relative)
        if not path.is_file():
            raise StoredFileMissingError(f"{relative} is missing from the data directory")
        return path

    @contextlib.contextmanager
    def local_copy(self, relative: str) -> Iterator[Path]:
        yield self._existing(relative)

    def local_path(self, relative: str) -> Path | None:
        return self._existing(relative)

    def open_stream(self, relative: str) -> StoredStream:
        f = self._existing(relative).open("rb")
        size = os.fstat(f.fileno()).st_size
        return StoredStream(size, iter(lambda: f.read(STREAM_CHUNK), b""), f.close)

    def remove(self, relative: str) -> None:
        self.absolute(relative).unlink(missing_ok=True)

    def files(self, category: str) -> list[str]:
        base = self.root / category
        if not base.is_dir():
            return []
        return sorted(str(p.relative_to(self.root)) for p in base.rglob("*") if p.is_file())

    def check(self) -> str:
        if not os.access(self.tmp_dir, os.W_OK):
            raise StorageUnavailableError(f"the data directory {self.root} is not writable")
        return "ok (local directory)"


class S3Storage(Storage):
    """Objects in an S3-compatible bucket; ``spool`` holds temp files and the read cache.

    ``client`` is made on first use, so a prefork worker child makes its own (boto3 clients
    must not cross a fork). ``cache_bytes`` bounds the local read cache [B]; 0 turns it off
    (each :meth:`local_copy` then downloads to a temp file and removes it afterwards).
    """

    kind = "s3"

    def __init__(
        self,
        spool: Path,
        bucket: str,
        *,
        prefix: str = "",
        endpoint_url: str | None = None,
        region: str | None = None,
        access_key_id: str | None = None,
        secret_access_key: str | None = None,
        cache_bytes: int = 0,
        timeout_s: float = 30.0,
    ) -> None:
        super().__init__(spool)
        self.bucket = bucket
        self.prefix = prefix.strip("/") + "/" if prefix.strip("/") else ""
        self.endpoint_url = endpoint_url
        self.region = region
        self._credentials = (access_key_id, secret_access_key)
        self.cache_bytes = cache_bytes
        self.cache_dir = self.spool / "s3-cache"
        self.timeout_s = timeout_s

    def _make_client(self, timeout_s: float, attempts: int) -> Any:
        import boto3
        from botocore.config import Config

        key_id, secret = self._credentials
        config = Config(
            connect_timeout=timeout_s,
            read_timeout=timeout_s,
            retries={"max_attempts": attempts, "mode": "standard"},
            # MinIO, Ceph and the test server answer at one host: path-style addressing.
            s3={"addressing_style": "path" if self.endpoint_url else "auto"},
        )
        # A session of its own: boto3's default session is not thread-safe to create from.
        return boto3.session.Session().client(
            "s3",
            endpoint_url=self.endpoint_url,
            region_name=self.region,
            aws_access_key_id=key_id,
            aws_secret_access_key=secret,
            config=config,
        )

    @cached_property
    def client(self) -> Any:
        return self._make_client(self.timeout_s, attempts=3)

    @cached_property
    def _transfer(self) -> Any:
        from boto3.s3.transfer import TransferConfig

        return TransferConfig(
            multipart_threshold=MULTIPART_THRESHOLD, multipart_chunksize=MULTIPART_THRESHOLD
        )

    def key(self, relative: str) -> str:
        return self.prefix + checked_relative(relative)

    @property
    def where(self) -> str:
        """The bucket and prefix, for messages."""
        return f"s3://{self.bucket}/{self.prefix}"

    # --- errors ----------------------------------------------------------------------------

    def _failure(self, exc: Exception, doing: str) -> StorageUnavailableError:
        """A boto3 error as a sentence naming the problem and the setting behind it."""
        from botocore.exceptions import ClientError, EndpointConnectionError, NoCredentialsError

        misconfigured = True
        if isinstance(exc, ClientError):
            code = str(exc.response.get("Error", {}).get("Code", ""))
            status = exc.response.get("ResponseMetadata", {}).get("HTTPStatusCode")
            if code == "NoSuchBucket" or (code == "404" and doing == "check"):
                why = f"bucket {self.bucket!r} does not exist (TUBEWATCH_S3_BUCKET)"
            elif code in ("InvalidAccessKeyId", "SignatureDoesNotMatch", "AccessDenied", "403"):
                why = (
                    f"access to bucket {self.bucket!r} refused ({code}): check the credentials "
                    "(TUBEWATCH_S3_ACCESS_KEY_ID / AWS_ACCESS_KEY_ID and the secret key) and "
                    "the bucket's policy"
                )
            else:
                why, misconfigured = f"{code or status}: {exc}", False
        elif isinstance(exc, NoCredentialsError):
            why = "no credentials: set AWS_ACCESS_KEY_ID and AWS_SECRET_ACCESS_KEY"
        elif isinstance(exc, EndpointConnectionError):
            where = self.endpoint_url or "the AWS endpoint"
            why, misconfigured = f"unreachable at {where} (TUBEWATCH_S3_ENDPOINT_URL)", False
        else:
            why, misconfigured = f"{type(exc).__name__}: {exc}", False
        return StorageUnavailableError(
            f"object store {self.where}: {doing} failed: {why}", misconfigured=misconfigured
        )

    @staticmethod
    def _is_missing(exc: Exception) -> bool:
        from botocore.exceptions import ClientError

        if not isinstance(exc, ClientError):
            return False
        return str(exc.response.get("Error", {}).get("Code", "")) in ("404", "NoSuchKey")

    @contextlib.contextmanager
    def _calls(self, doing: str, relative: str | None = None) -> Iterator[None]:
        """Translate boto3's errors: a missing key, or the store unusable."""
        from botocore.exceptions import BotoCoreError, ClientError

        try:
            yield
        except (ClientError, BotoCoreError) as exc:
            if relative is not None and self._is_missing(exc):
                # A HEAD answers a bare 404 for a missing bucket too: tell the two apart.
                try:
                    self.client.head_bucket(Bucket=self.bucket)
                except (ClientError, BotoCoreError) as bucket_exc:
                    raise self._failure(bucket_exc, "check") from exc
                raise StoredFileMissingError(
                    f"{relative} is missing from the object store {self.where}"
                ) from exc
            raise self._failure(exc, doing) from exc

    # --- the interface ---------------------------------------------------------------------

    def _place(self, temp: Path, relative: str, sha256: str) -> None:
        with self._calls("upload"):
            self.client.upload_file(
                str(temp),
                self.bucket,
                self.key(relative),
                ExtraArgs={"Metadata": {"sha256": sha256}},
                Config=self._transfer,
            )
        self._keep(temp, relative)  # this process likely reads it next (an export, a check)

    def exists(self, relative: str) -> bool:
        try:
            self._head(relative)
        except StoredFileMissingError:
            return False
        return True

    def _head(self, relative: str) -> int:
        with self._calls("head", relative):
            head = self.client.head_object(Bucket=self.bucket, Key=self.key(relative))
        return int(head["ContentLength"])

    @contextlib.contextmanager
    def local_copy(self, relative: str) -> Iterator[Path]:
        self._head(relative)  # a removed object is missing here too, cached or not
        suffix = PurePosixPath(relative).suffix
        link = self.temp_path(suffix)
        try:
            if not self._link_cached(relative, link):
                self._download(relative, link)
                if self.cache_bytes > 0:
                    self._keep(link, relative, leave_link=True)
            yield link
        finally:
            link.unlink(missing_ok=True)

    def _download(self, relative: str, target: Path) -> None:
        partial = target.with_name(target.name + ".part")
        try:
            with self._calls("download", relative):
                self.client.download_file(
                    self.bucket, self.key(relative), str(partial), Config=self._transfer
                )
            os.replace(partial, target)
        finally:
            partial.unlink(missing_ok=True)

    def local_path(self, relative: str) -> Path | None:
        return None

    def open_stream(self, relative: str) -> StoredStream:
        with self._calls("read", relative):
            got = self.client.get_object(Bucket=self.bucket, Key=self.key(relative))
        body = got["Body"]
        return StoredStream(
            int(got["ContentLength"]), body.iter_chunks(chunk_size=STREAM_CHUNK), body.close
        )

    def remove(self, relative: str) -> None:
        with self._calls("delete"):
            self.client.delete_object(Bucket=self.bucket, Key=self.key(relative))
        (self.cache_dir / checked_relative(relative)).unlink(missing_ok=True)

    def files(self, category: str) -> list[str]:
        found: list[str] = []
        with self._calls("list"):
            pages = self.client.get_paginator("list_objects_v2").paginate(
                Bucket=self.bucket, Prefix=f"{self.prefix}{checked_relative(category)}/"
            )
            for page in pages:
                found.extend(str(o["Key"])[len(self.prefix) :] for o in page.get("Contents", []))
        return sorted(found)

    @cached_property
    def _check_client(self) -> Any:
        # Short timeouts and one attempt: readiness must answer while the store is down.
        return self._make_client(timeout_s=2.0, attempts=1)

    def check(self) -> str:
        with self._calls("check"):
            self._check_client.head_bucket(Bucket=self.bucket)
        return f"ok (s3 {self.where})"

    # --- the read cache (content-addressed names never go stale) ---------------------------

    def _link_cached(self, relative: str, link: Path) -> bool:
        """Hard-link the cached copy to ``link`` (no bytes copied; an eviction meanwhile
        leaves the link whole). False when it is not cached."""
        cached = self.cache_dir / checked_relative(relative)
        try:
            os.link(cached, link)
            os.utime(cached)  # most recently used
        except FileNotFoundError:
            return False
        return True

    def _keep(self, local: Path, relative: str, *, leave_link: bool = False) -> None:
        """Put ``local`` into the cache under ``relative`` (moved, or linked when the caller
        still uses it), then evict the least recently used files past ``cache_bytes``."""
        if self.cache_bytes <= 0:
            if not leave_link:
                local.unlink(missing_ok=True)
            return
        cached = self.cache_dir / checked_relative(relative)
        cached.parent.mkdir(parents=True, exist_ok=True)
        if leave_link:
            with contextlib.suppress(FileExistsError):
                os.link(local, cached)
        else:
            os.replace(local, cached)
        self._evict(keep=cached)

    def _evict(self, keep: Path) -> None:
        entries = []
        for path in self.cache_dir.rglob("*"):
            with contextlib.suppress(FileNotFoundError):
                if path.is_file():
                    st = path.stat()
                    entries.append((st.st_mtime, st.st_size, path))
        total = sum(size for _, size, _ in entries)
        for _, size, path in sorted(entries):
            if total <= self.cache_bytes:
                break
            if path != keep:
                path.unlink(missing_ok=True)
                total -= size

    def clear_cache(self) -> None:
        """Drop the local read cache (tests; an operator may simply delete the folder)."""
        shutil.rmtree(self.cache_dir, ignore_errors=True)


def open_storage(settings: Settings) -> Storage:
    """The store ``settings`` describe (``TUBEWATCH_STORAGE``: ``local`` or ``s3``)."""
    if settings.storage == "local":
        return LocalStorage(settings.data_path)
    assert settings.s3_bucket is not None  # Settings refuses s3 without a bucket
    secret = settings.s3_secret_access_key
    return S3Storage(
        settings.data_path,
        settings.s3_bucket,
        prefix=settings.s3_prefix,
        endpoint_url=settings.s3_endpoint_url,
        region=settings.s3_region,
        access_key_id=settings.s3_access_key_id,
        secret_access_key=secret.get_secret_value() if secret is not None else None,
        cache_bytes=settings.s3_cache_bytes,
    )


def _fsync_dir(directory: Path) -> None:
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
