"""Who may do what: bearer tokens with roles, and the signed tickets of viewer links.

Tokens: only the sha256 of a token is stored. Roles: ``mover`` uploads scans, ``operator`` reads
and reviews anomalies, ``admin`` manages tubes, segments, movers and tokens and may do
everything. A token is 256 random bits, so a plain sha256 (no salt, no slow hash) is enough to
keep a stolen database from yielding tokens.

Viewer tickets: the 3D viewer (``tubewatch viewer``, viser) has no login of its own, so it shows
a comparison only to a browser holding a ticket this API signed (HMAC-SHA256 with a server
secret) for one comparison and one operator token, valid for ``viewer_link_ttl_s``. The viewer
holds neither the secret nor a token: it hands the ticket back (``TICKET_HEADER``) and the API
checks signature, expiry and that the token is not revoked.
"""

from __future__ import annotations

import base64
import hashlib
import hmac
import os
import re
import secrets
import time
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from functools import lru_cache
from pathlib import Path

import sqlalchemy as sa
from sqlalchemy.orm import Session

from backend.core.errors import ServiceError
from backend.core.settings import Settings
from backend.models import ROLES, ApiToken, utcnow

TOKEN_PREFIX = "tw_"
LAST_USED_RESOLUTION = timedelta(minutes=1)
_TICKET = re.compile(r"v1\.(\d{1,12})\.(\d{1,12})\.(\d{1,12})\.([A-Za-z0-9_-]{43})")


def new_token_secret() -> str:
    return TOKEN_PREFIX + secrets.token_urlsafe(32)


def hash_token(secret: str) -> str:
    return hashlib.sha256(secret.encode("utf-8")).hexdigest()


def create_token(session: Session, *, role: str, name: str = "") -> tuple[ApiToken, str]:
    """A new token row and its secret (shown once, never stored)."""
    if role not in ROLES:
        raise ValueError(f"unknown role {role!r}: expected one of {', '.join(ROLES)}")
    secret = new_token_secret()
    token = ApiToken(name=name or f"{role} token", role=role, token_hash=hash_token(secret))
    session.add(token)
    session.flush()
    return token, secret


def authenticate(session: Session, secret: str) -> ApiToken | None:
    """The live token matching ``secret``, or None."""
    if not secret.startswith(TOKEN_PREFIX) or len(secret) > 200:
        return None
    digest = hash_token(secret)
    token = session.scalar(sa.select(ApiToken).where(ApiToken.token_hash == digest))
    if token is None or token.revoked_at is not None:
        return None
    # The lookup is by hash already; compare again in constant time for good measure.
    if not hmac.compare_digest(token.token_hash, digest):
        return None
    now = utcnow()
    if token.last_used_at is None or now - token.last_used_at > LAST_USED_RESOLUTION:
        token.last_used_at = now
        session.commit()
    return token


def allows(role: str, allowed: tuple[str, ...]) -> bool:
    """Admin may do everything; other roles only what the route lists."""
    return role == "admin" or role in allowed


# --- viewer tickets ---------------------------------------------------------------------


@dataclass(frozen=True)
class VerifiedTicket:
    comparison_id: int
    token_id: int
    expires_at: datetime


@lru_cache(maxsize=16)
def _stored_key(path: Path) -> bytes:
    """The random key kept at ``path``, made once (shared by every API process of a deployment,
    as the data directory is)."""
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
        temp = path.with_name(f".{secrets.token_hex(8)}.tmp")
        fd = os.open(temp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(secrets.token_hex(32))
        try:
            os.link(temp, path)  # atomic and never overwrites: the first process wins
        except FileExistsError:
            pass
        finally:
            temp.unlink()
    return path.read_text().strip().encode("ascii")


def viewer_key(settings: Settings) -> bytes:
    """The HMAC key of viewer links: TUBEWATCH_VIEWER_SECRET, else one kept in the data
    directory."""
    if settings.viewer_secret:
        return settings.viewer_secret.encode("utf-8")
    return _stored_key(settings.data_path / "secrets" / "viewer-link.key")


def ticket_signature(key: bytes, payload: str) -> str:
    """The ticket's signature over ``payload`` (``v1.<comparison>.<expires>.<token>``)."""
    digest = hmac.new(key, f"tubewatch-viewer-link.{payload}".encode(), hashlib.sha256).digest()
    return base64.urlsafe_b64encode(digest).rstrip(b"=").decode("ascii")


def sign_ticket(settings: Settings, comparison_id: int, token_id: int) -> tuple[str, datetime]:
    """A viewer ticket for one comparison and the token that asked, and when it expires."""
    expires = int(time.time()) + settings.viewer_link_ttl_s
    payload = f"v1.{comparison_id}.{expires}.{token_id}"
    ticket = f"{payload}.{ticket_signature(viewer_key(settings), payload)}"
    return ticket, datetime.fromtimestamp(expires, UTC)


def verify_ticket(settings: Settings, session: Session, ticket: str) -> VerifiedTicket:
    """The ticket's claims; 401 when it is malformed, forged, expired or its token revoked."""
    refused = ServiceError(
        401, "viewer link invalid or expired: open the viewer from the dashboard"
    )
    match = _TICKET.fullmatch(ticket.strip())
    if match is None:
        raise refused
    cid, expires, tid, signature = match.groups()
    expected = ticket_signature(viewer_key(settings), f"v1.{cid}.{expires}.{tid}")
    if not hmac.compare_digest(signature, expected) or int(expires) < time.time():
        raise refused
    token = session.get(ApiToken, int(tid))
    if token is None or token.revoked_at is not None or not allows(token.role, ("operator",)):
        raise refused
    return VerifiedTicket(
        comparison_id=int(cid),
        token_id=int(tid),
        expires_at=datetime.fromtimestamp(int(expires), UTC),
    )
