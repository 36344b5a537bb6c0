"""Standard Webhooks signatures: secrets, signing and verification.

The scheme (Standard Webhooks 1.0, "Signature scheme"): the sender signs the bytes
``"{webhook-id}.{webhook-timestamp}.{body}"`` with HMAC-SHA256 under the endpoint's secret and
sends ``v1,<base64 digest>`` in ``webhook-signature``. While a secret is rotated the header
carries one signature per secret, space separated, and the receiver accepts the delivery when
any of them matches its secret. Secrets are written ``whsec_<base64 of 24-64 random bytes>``.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import hmac
import re
import secrets as _secrets
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime

SECRET_PREFIX = "whsec_"
SIGNATURE_VERSION = "v1"
DEFAULT_TOLERANCE_S = 300
"""Replay window of the specification: five minutes either side of the receiver's clock."""

SECRET_BYTES = 32
_SECRET_MIN_BYTES = 24
_SECRET_MAX_BYTES = 64
# The id goes into a header and into the signed bytes: visible ASCII only, so no header
# injection and no whitespace that a receiver might trim before verifying.
_MESSAGE_ID = re.compile(r"[\x21-\x7e]{1,256}")


class WebhookVerificationError(Exception):
    """A delivery failed verification; the message says why (never which secret was tried)."""


@dataclass(frozen=True)
class VerifiedWebhook:
    """What a verified delivery tells the receiver.

    msg_id: the ``webhook-id``, the same on every retry: the receiver's idempotency key.
    sent_at: the ``webhook-timestamp`` of this attempt (UTC).
    """

    msg_id: str
    sent_at: datetime


def generate_secret() -> str:
    """A new endpoint secret, ``whsec_`` + base64 of 32 random bytes."""
    return SECRET_PREFIX + base64.b64encode(_secrets.token_bytes(SECRET_BYTES)).decode("ascii")


def new_message_id() -> str:
    """A fresh ``webhook-id`` (``msg_`` + 22 URL-safe random characters).

    Created once per message (with its outbox row), never per attempt.
    """
    return "msg_" + _secrets.token_urlsafe(16)


def secret_key(secret: str) -> bytes:
    """The HMAC key of a ``whsec_`` secret; ValueError unless it is base64 of 24-64 bytes."""
    encoded = secret.removeprefix(SECRET_PREFIX)
    try:
        key = base64.b64decode(encoded, validate=True)
    except binascii.Error as exc:
        raise ValueError("webhook secret is not valid base64 after the whsec_ prefix") from exc
    if not _SECRET_MIN_BYTES <= len(key) <= _SECRET_MAX_BYTES:
        raise ValueError(
            f"webhook secret holds {len(key)} bytes; the specification asks for "
            f"{_SECRET_MIN_BYTES}-{_SECRET_MAX_BYTES}"
        )
    return key


def _digest_b64(key: bytes, msg_id: str, timestamp_s: int, body: bytes) -> str:
    signed = f"{msg_id}.{timestamp_s}.".encode() + body
    return base64.b64encode(hmac.new(key, signed, hashlib.sha256).digest()).decode("ascii")


def sign(msg_id: str, timestamp_s: int, body: bytes, secrets: Sequence[str]) -> str:
    """The ``webhook-signature`` header value: one ``v1,<base64>`` per secret, space separated.

    msg_id: the message's ``webhook-id``.
    timestamp_s: the attempt's ``webhook-timestamp``, integer Unix seconds.
    body: the exact bytes sent as the request body.
    secrets: the endpoint's current secret, plus the previous one while it is rotated.
    """
    if not _MESSAGE_ID.fullmatch(msg_id):
        raise ValueError("webhook id must be 1-256 visible ASCII characters")
    if not secrets:
        raise ValueError("at least one secret is needed to sign a webhook")
    return " ".join(
        f"{SIGNATURE_VERSION},{_digest_b64(secret_key(s), msg_id, timestamp_s, body)}"
        for s in secrets
    )


def verify(
    headers: Mapping[str, str],
    body: bytes,
    secret: str,
    tolerance_s: float = DEFAULT_TOLERANCE_S,
    now: datetime | None = None,
) -> VerifiedWebhook:
    """Check a received delivery the way a receiver should; raises WebhookVerificationError.

    headers: the request headers; names are matched case-insensitively.
    body: the raw request body, before any JSON parsing.
    tolerance_s: how far ``webhook-timestamp`` may lie from ``now``, either way, seconds.
    now: the receiver's clock (UTC aware); the system clock when None.
    """
    lowered = {name.lower(): value for name, value in headers.items()}
    values = {}
    for name in ("webhook-id", "webhook-timestamp", "webhook-signature"):
        if not lowered.get(name):
            raise WebhookVerificationError(f"missing header {name}")
        values[name] = lowered[name].strip()
    msg_id, timestamp_text = values["webhook-id"], values["webhook-timestamp"]
    if not timestamp_text.isascii() or not timestamp_text.isdigit():
        raise WebhookVerificationError("webhook-timestamp is not integer Unix seconds")
    timestamp_s = int(timestamp_text)
    now_s = (now or datetime.now(UTC)).timestamp()
    # Checked before the signature so that a replayed old delivery is refused as stale even
    # when its signature is genuine.
    if timestamp_s < now_s - tolerance_s:
        raise WebhookVerificationError(
            f"webhook-timestamp is {now_s - timestamp_s:.0f} s old (tolerance {tolerance_s:g} s)"
        )
    if timestamp_s > now_s + tolerance_s:
        raise WebhookVerificationError(
            f"webhook-timestamp is {timestamp_s - now_s:.0f} s in the future "
            f"(tolerance {tolerance_s:g} s)"
        )
    expected = _digest_b64(secret_key(secret), msg_id, timestamp_s, body).encode("ascii")
    matched = False
    for entry in values["webhook-signature"].split():
        version, _, signature = entry.partition(",")
        # Every entry is compared (no early exit) and unknown versions are skipped, as the
        # specification asks, so that a future v2 next to v1 does not break this receiver.
        if version == SIGNATURE_VERSION and hmac.compare_digest(
            signature.encode("ascii", "replace"), expected
        ):
            matched = True
    if not matched:
        raise WebhookVerificationError("no v1 signature matches the secret")
    return VerifiedWebhook(msg_id=msg_id, sent_at=datetime.fromtimestamp(timestamp_s, UTC))
