"""Deployment settings: one env-driven object for the API, the worker and the CLI.

Embedded default (no DATABASE_URL, no REDIS_URL): SQLite, a SQLite-backed Celery broker and the
stored files all live under ``data_dir``. Set DATABASE_URL (PostgreSQL) and REDIS_URL for the
distributed mode, where any number of API and worker processes share one database, one broker
and one data directory, or, with ``TUBEWATCH_STORAGE=s3``, one bucket of an S3-compatible store
(``data_dir`` is then each process's local spool: temp files, run journals, a read cache).
"""

from __future__ import annotations

import re
from functools import lru_cache
from pathlib import Path
from typing import Literal
from urllib.parse import urlsplit

from pydantic import AliasChoices, Field, SecretStr, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict
from sqlalchemy.engine import make_url

# Passwords that ship in examples (docker-compose.yml defaults, MinIO's own); refused outside
# development.
KNOWN_DEFAULT_SECRETS = frozenset({"changethis", "postgres", "password", "tubewatch", "minioadmin"})
# S3 bucket names: 3-63 lower-case letters, digits, dots and hyphens, a letter or digit at
# both ends (the rules every S3-compatible store shares).
BUCKET_NAME = re.compile(r"^[a-z0-9][a-z0-9.-]{1,61}[a-z0-9]$")


class Settings(BaseSettings):
    """Everything that differs between one deployment and another (env prefix TUBEWATCH_)."""

    model_config = SettingsConfigDict(
        env_prefix="TUBEWATCH_", populate_by_name=True, extra="ignore"
    )

    environment: Literal["development", "staging", "production"] = "development"
    data_dir: Path = Path("data")
    database_url: str | None = Field(
        default=None, validation_alias=AliasChoices("TUBEWATCH_DATABASE_URL", "DATABASE_URL")
    )
    redis_url: str | None = Field(
        default=None, validation_alias=AliasChoices("TUBEWATCH_REDIS_URL", "REDIS_URL")
    )
    broker_url: str | None = None
    """Overrides the broker derived from REDIS_URL / the data directory."""
    queue_name: str = "tubewatch"
    redis_key_prefix: str = ""
    """Prefix for every broker key in Redis, so several deployments can share one server."""

    # --- where scans, bags and artefacts are stored (backend.core.storage) ---------------
    storage: Literal["local", "s3"] = "local"
    """``local``: files under ``data_dir``; ``s3``: objects in ``s3_bucket``."""
    s3_bucket: str | None = None
    s3_prefix: str = ""
    """Key prefix inside the bucket, so several deployments can share one (``site-a/``)."""
    s3_endpoint_url: str | None = None
    """An S3-compatible store's URL (MinIO: ``http://minio:9000``); unset for AWS S3."""
    s3_region: str | None = Field(
        default=None, validation_alias=AliasChoices("TUBEWATCH_S3_REGION", "AWS_DEFAULT_REGION")
    )
    s3_access_key_id: str | None = Field(
        default=None,
        validation_alias=AliasChoices("TUBEWATCH_S3_ACCESS_KEY_ID", "AWS_ACCESS_KEY_ID"),
    )
    """Unset (with the secret): boto3's own chain (profile, instance or task role)."""
    s3_secret_access_key: SecretStr | None = Field(
        default=None,
        validation_alias=AliasChoices("TUBEWATCH_S3_SECRET_ACCESS_KEY", "AWS_SECRET_ACCESS_KEY"),
    )
    s3_cache_bytes: int = Field(default=2 * 1024**3, ge=0)
    """Local read cache of objects the worker and the API read as files [B]; 0: none."""

    auto_migrate: bool = False
    """Run ``alembic upgrade head`` at start-up instead of refusing an unmigrated database."""
    max_upload_bytes: int = Field(default=512 * 1024 * 1024, ge=1024)
    upload_chunk_bytes: int = 1024 * 1024
    auto_compare: bool = True
    """Queue a comparison by itself when a comparison scan reaches a segment with a reference."""
    default_threshold_m: float = Field(default=0.02, ge=0.005, le=0.5)

    # --- what one request may send (every other bound is in backend.schemas) -------------
    max_json_bytes: int = Field(default=1024 * 1024, ge=1024)
    """Largest JSON body; a larger one is 413 before it is parsed."""
    body_min_bytes_per_s: float = Field(default=64 * 1024, gt=0)
    """A body (upload or JSON) must arrive at least this fast on average, after the grace."""
    body_grace_s: float = Field(default=10.0, gt=0)
    body_idle_timeout_s: float = Field(default=30.0, gt=0)
    """No byte of a body for this long: 408."""
    tmp_max_age_s: float = Field(default=3600.0, gt=0)
    """Temp files older than this (left by a killed process) are removed at start-up."""

    # --- throttles and quotas, per client address and per token ---------------------------
    auth_failures_per_minute: int = Field(default=30, ge=1)
    """Bad tokens from one address within a minute before it gets 429 for the rest of it."""
    token_requests_per_minute: int = Field(default=1200, ge=1)
    uploads_per_token_per_hour: int = Field(default=1000, ge=1)
    upload_bytes_per_token_per_day: int = Field(default=200 * 1024**3, ge=1)
    comparisons_per_token_per_hour: int = Field(default=600, ge=1)
    """Comparisons a token may request over the API (those an upload queues do not count)."""
    runs_per_token_per_day: int = Field(default=500, ge=1)
    """Mover runs (streams and bags) a token may start."""

    task_time_limit_s: int = Field(default=1800, ge=1)
    """Time budget of one comparison: past it the job is stopped and marked failed with the
    reason, and the worker goes on with the next one."""
    task_kill_grace_s: int = Field(default=60, ge=1)
    """After the budget, how long the comparison may take to stop before its process is
    killed (the core's native code does not see the soft limit until it returns)."""
    requeue_queued_after_s: float = Field(default=120.0, gt=0)
    """A job still queued after this is sent again (its message may have been lost with a
    broker restart); a duplicate message is harmless."""
    task_max_retries: int = 5
    task_retry_backoff_s: float = 2.0
    heartbeat_interval_s: float = 5.0
    stale_after_s: float = 60.0
    """A running job whose heartbeat is older than this has no live owner and is re-queued."""
    recovery_interval_s: float = 60.0
    broker_polling_interval_s: float = 0.1
    """Polling of the local SQLite broker (Redis needs none)."""

    public_url: str = "http://localhost:8000"
    """Base URL people reach the API and dashboard at (links in webhook payloads)."""
    webhook_allowed_hosts: str = ""
    """Comma-separated host names or addresses that may receive webhooks although private or
    loopback (the SSRF guard refuses those otherwise)."""
    webhook_timeout_s: float = 10.0
    """Bound on one delivery attempt (resolve, connect, send, read)."""
    webhook_retry_base_s: float = 60.0
    """First retry wait; later ones grow 3x, capped at 6 h, half jittered (webhooks.retry)."""
    webhook_max_attempts: int = 10
    webhook_sweep_interval_s: float = 5.0
    """How often a worker looks for due webhook messages (retries, lost tasks)."""
    webhook_dispatch_lease_s: float = 60.0
    """A message sent to the queue but not attempted within this is sent again."""

    log_format: Literal["json", "text"] = "text"
    """``json``: one JSON object per log line (for a log collector); ``text``: for people.
    Either way every line names its request id and comparison job (backend.core.logs)."""
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = "INFO"
    worker_metrics_port: int | None = Field(default=None, ge=1, le=65535)
    """Where a worker process serves its Prometheus metrics (tasks by name and outcome, their
    durations); unset (the default, embedded or not): it serves none."""
    worker_metrics_host: str = "127.0.0.1"
    """The address the worker's metrics port listens on (docker-compose: 0.0.0.0)."""

    viewer_port: int = Field(default=8080, ge=1, le=65535)
    """The port ``tubewatch serve`` starts the viewer on, and viewer links' port when
    ``viewer_url`` is unset."""
    viewer_url: str | None = None
    """Public base URL of ``tubewatch viewer``; default: ``public_url``'s host, port 8080
    (never the Host header of a request)."""
    viewer_secret: str | None = Field(default=None, min_length=32)
    """HMAC key of viewer links; default: generated once into the data directory."""
    viewer_link_ttl_s: int = Field(default=600, ge=10, le=24 * 3600)
    """How long a viewer link opens its comparison."""

    @model_validator(mode="after")
    def _object_store_named(self) -> Settings:
        if self.storage != "s3":
            return self
        if not self.s3_bucket:
            raise ValueError(
                "TUBEWATCH_STORAGE=s3 needs TUBEWATCH_S3_BUCKET (the bucket scans and "
                "artefacts are stored in)"
            )
        if not BUCKET_NAME.match(self.s3_bucket):
            raise ValueError(
                f"TUBEWATCH_S3_BUCKET {self.s3_bucket!r} is not a bucket name: 3-63 lower-case "
                "letters, digits, dots and hyphens"
            )
        if any(part in ("..", ".") for part in self.s3_prefix.split("/")):
            raise ValueError(f"TUBEWATCH_S3_PREFIX {self.s3_prefix!r} may not hold . or ..")
        if (self.s3_access_key_id is None) != (self.s3_secret_access_key is None):
            raise ValueError(
                "set both the S3 access key id and its secret key (TUBEWATCH_S3_ACCESS_KEY_ID "
                "and TUBEWATCH_S3_SECRET_ACCESS_KEY, or AWS_ACCESS_KEY_ID and "
                "AWS_SECRET_ACCESS_KEY), or neither"
            )
        return self

    @model_validator(mode="after")
    def _refuse_default_secrets(self) -> Settings:
        if self.environment == "development":
            return self
        for name in ("database_url", "redis_url", "broker_url"):
            value = getattr(self, name)
            if not value or "://" not in value:
                continue
            password = make_url(value.removeprefix("sqla+")).password
            if password is not None and str(password) in KNOWN_DEFAULT_SECRETS:
                raise ValueError(
                    f"{name} uses the example password {str(password)!r}; "
                    f"set a real secret for the {self.environment} environment"
                )
        secret = self.s3_secret_access_key
        if self.storage == "s3" and secret and secret.get_secret_value() in KNOWN_DEFAULT_SECRETS:
            raise ValueError(
                "the S3 secret key is an example one; set a real secret for the "
                f"{self.environment} environment"
            )
        return self

    @property
    def data_path(self) -> Path:
        return self.data_dir.expanduser().resolve()

    @property
    def embedded(self) -> bool:
        """True when the database is the SQLite file under the data directory."""
        return not self.database_url

    @property
    def sqlalchemy_url(self) -> str:
        if self.database_url:
            url = self.database_url
            # Plain postgresql:// would pick psycopg2, which is not installed; psycopg 3 is.
            if url.startswith("postgresql://") or url.startswith("postgres://"):
                url = "postgresql+psycopg://" + url.split("://", 1)[1]
            return url
        return f"sqlite:///{self.data_path / 'tubewatch.sqlite'}"

    @property
    def celery_broker_url(self) -> str:
        if self.broker_url:
            return self.broker_url
        if self.redis_url:
            return self.redis_url
        return f"sqla+sqlite:///{self.data_path / 'broker.sqlite'}"

    @property
    def uses_redis(self) -> bool:
        return self.celery_broker_url.startswith(("redis://", "rediss://", "redis+socket://"))

    @property
    def redis_visibility_timeout_s(self) -> int:
        """Above the longest task, so Redis never hands a running job to a second worker."""
        return int((self.task_time_limit_s + self.task_kill_grace_s) * 1.5) + 600

    @property
    def viewer_base_url(self) -> str:
        """Where viewer links point: ``viewer_url``, else ``public_url``'s host on
        ``viewer_port`` (8080)."""
        if self.viewer_url:
            return self.viewer_url.rstrip("/")
        public = urlsplit(self.public_url)
        host = public.hostname or "localhost"
        host = f"[{host}]" if ":" in host else host
        return f"{public.scheme or 'http'}://{host}:{self.viewer_port}"


@lru_cache
def get_settings() -> Settings:
    """The process-wide settings, read once from the environment."""
    return Settings()
