"""Bearer tokens with roles. Only the sha256 of a token is stored.

Roles: ``mover`` uploads scans, ``operator`` reads and reviews anomalies, ``admin`` manages
tubes, segments and tokens and may do everything. A token is 256 random bits, so a plain
sha256 (no salt, no slow hash) is enough to keep a stolen database from yielding tokens.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
from datetime import timedelta

import sqlalchemy as sa
from sqlalchemy.orm import Session

from backend.models import ROLES, ApiToken, utcnow

TOKEN_PREFIX = "tw_"
LAST_USED_RESOLUTION = timedelta(minutes=1)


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
