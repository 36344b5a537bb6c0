"""Per-token quotas, counted from what the database holds already (no table of their own).

Uploads: scans a token added in the last hour, and their bytes in the last day. Comparisons:
those a token asked for over the API in the last hour (uploads queue theirs by themselves).
Runs: ``backend.services.stream.check_run_quota``. A quota passed is 429 with ``Retry-After``.
"""

from __future__ import annotations

from datetime import timedelta

import sqlalchemy as sa
from sqlalchemy.orm import Session

from backend.core.errors import ServiceError
from backend.core.settings import Settings
from backend.models import ApiToken, Comparison, Scan, utcnow


def _exceeded(what: str, used: int, limit: int, window: str, retry_s: int) -> ServiceError:
    return ServiceError(
        429,
        f"this token has used its quota of {what}: {used} in the last {window}, the limit is "
        f"{limit}",
        problem="quota-exceeded",
        headers={"Retry-After": str(retry_s)},
    )


def check_upload_quota(session: Session, settings: Settings, token: ApiToken) -> None:
    """Refuse an upload once the token has added its hour's scans or its day's bytes."""
    now = utcnow()
    mine = Scan.uploaded_by_token_id == token.id
    count = session.scalar(
        sa.select(sa.func.count()).where(mine, Scan.uploaded_at >= now - timedelta(hours=1))
    )
    if (count or 0) >= settings.uploads_per_token_per_hour:
        raise _exceeded("uploads", int(count or 0), settings.uploads_per_token_per_hour, "hour", 60)
    size = session.scalar(
        sa.select(sa.func.coalesce(sa.func.sum(Scan.size_bytes), 0)).where(
            mine, Scan.uploaded_at >= now - timedelta(days=1)
        )
    )
    if int(size or 0) >= settings.upload_bytes_per_token_per_day:
        limit = settings.upload_bytes_per_token_per_day
        raise _exceeded("upload bytes", int(size or 0), limit, "24 h", 3600)


def check_comparison_quota(session: Session, settings: Settings, token: ApiToken) -> None:
    """Refuse a requested comparison once the token has asked for its hour's worth."""
    count = session.scalar(
        sa.select(sa.func.count()).where(
            Comparison.requested_by_token_id == token.id,
            Comparison.trigger == "api",
            Comparison.created_at >= utcnow() - timedelta(hours=1),
        )
    )
    limit = settings.comparisons_per_token_per_hour
    if (count or 0) >= limit:
        raise _exceeded("requested comparisons", int(count or 0), limit, "hour", 60)
