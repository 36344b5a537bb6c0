"""Signing and verification, including the Standard Webhooks published test vector."""

from __future__ import annotations

import base64
import re
from datetime import UTC, datetime, timedelta

import pytest
from hypothesis import given
from hypothesis import strategies as st

from backend.alarms.webhooks import (
    WebhookVerificationError,
    generate_secret,
    new_message_id,
    sign,
    verify,
)
from backend.alarms.webhooks.signing import secret_key

# The vector the Standard Webhooks reference libraries test against: a signature computed by
# someone else's implementation, so a receiver's stock library will accept ours.
VECTOR_SECRET = "whsec_MfKQ9r8GKYqrTwjUPD8ILPZIo2LaLaSw"
VECTOR_ID = "msg_p5jXN8AQM9LWM0D4loKWxJek"
VECTOR_TIMESTAMP_S = 1614265330
VECTOR_BODY = b'{"test": 2432232314}'
VECTOR_SIGNATURE = "v1,g0hM9SsE+OTPJTGt/tmIKtSyZlE3uFJELVlNIOLJ1OE="
VECTOR_NOW = datetime.fromtimestamp(VECTOR_TIMESTAMP_S, UTC)


def headers(msg_id: str, timestamp_s: int, signature: str) -> dict[str, str]:
    return {
        "Webhook-Id": msg_id,
        "Webhook-Timestamp": str(timestamp_s),
        "Webhook-Signature": signature,
    }


def test_the_published_vector_is_reproduced() -> None:
    assert sign(VECTOR_ID, VECTOR_TIMESTAMP_S, VECTOR_BODY, [VECTOR_SECRET]) == VECTOR_SIGNATURE
    # The prefix is optional in the specification's secret encoding.
    bare = VECTOR_SECRET.removeprefix("whsec_")
    assert sign(VECTOR_ID, VECTOR_TIMESTAMP_S, VECTOR_BODY, [bare]) == VECTOR_SIGNATURE
    got = verify(
        headers(VECTOR_ID, VECTOR_TIMESTAMP_S, VECTOR_SIGNATURE),
        VECTOR_BODY,
        VECTOR_SECRET,
        now=VECTOR_NOW,
    )
    assert got.msg_id == VECTOR_ID and got.sent_at == VECTOR_NOW


def test_generated_secrets_are_fresh_32_byte_keys() -> None:
    one, two = generate_secret(), generate_secret()
    assert one != two and one.startswith("whsec_")
    assert len(secret_key(one)) == 32 and base64.b64decode(one[6:]) == secret_key(one)
    assert re.fullmatch(r"msg_[A-Za-z0-9_-]{22}", new_message_id())


@pytest.mark.parametrize(
    "bad", ["whsec_not base64!", "whsec_" + base64.b64encode(b"short").decode(), ""]
)
def test_bad_secrets_are_refused(bad: str) -> None:
    with pytest.raises(ValueError):
        sign("msg_1", 1, b"{}", [bad])


def test_rotation_sends_one_signature_per_secret_and_each_verifies() -> None:
    old, new = generate_secret(), generate_secret()
    value = sign("msg_1", VECTOR_TIMESTAMP_S, b"{}", [new, old])
    entries = value.split(" ")
    assert len(entries) == 2
    assert all(re.fullmatch(r"v1,[A-Za-z0-9+/]{43}=", e) for e in entries)
    for secret in (old, new):
        verify(headers("msg_1", VECTOR_TIMESTAMP_S, value), b"{}", secret, now=VECTOR_NOW)
    with pytest.raises(WebhookVerificationError, match="no v1 signature"):
        verify(
            headers("msg_1", VECTOR_TIMESTAMP_S, value), b"{}", generate_secret(), now=VECTOR_NOW
        )


def test_unknown_versions_are_ignored_not_fatal() -> None:
    value = "v2,c29tZXRoaW5n " + VECTOR_SIGNATURE
    h = headers(VECTOR_ID, VECTOR_TIMESTAMP_S, value)
    verify(h, VECTOR_BODY, VECTOR_SECRET, now=VECTOR_NOW)
    # A v1 digest under another label is not accepted.
    relabelled = VECTOR_SIGNATURE.replace("v1,", "v1a,")
    with pytest.raises(WebhookVerificationError):
        h = headers(VECTOR_ID, VECTOR_TIMESTAMP_S, relabelled)
        verify(h, VECTOR_BODY, VECTOR_SECRET, now=VECTOR_NOW)


@pytest.mark.parametrize("missing", ["Webhook-Id", "Webhook-Timestamp", "Webhook-Signature"])
def test_a_missing_header_is_named(missing: str) -> None:
    h = headers(VECTOR_ID, VECTOR_TIMESTAMP_S, VECTOR_SIGNATURE)
    del h[missing]
    with pytest.raises(WebhookVerificationError, match=f"missing header {missing.lower()}"):
        verify(h, VECTOR_BODY, VECTOR_SECRET, now=VECTOR_NOW)


@pytest.mark.parametrize(
    ("offset_s", "message"), [(-301, "old"), (301, "future"), ("x", "integer")]
)
def test_timestamps_outside_the_tolerance_are_refused(offset_s: int | str, message: str) -> None:
    h = headers(VECTOR_ID, VECTOR_TIMESTAMP_S, VECTOR_SIGNATURE)
    if isinstance(offset_s, str):
        h["Webhook-Timestamp"] = offset_s
        now = VECTOR_NOW
    else:
        now = VECTOR_NOW - timedelta(seconds=offset_s)
    with pytest.raises(WebhookVerificationError, match=message):
        verify(h, VECTOR_BODY, VECTOR_SECRET, now=now)
    # Just inside the window the same delivery passes.
    if not isinstance(offset_s, str):
        inside = VECTOR_NOW - timedelta(seconds=offset_s * 299 / 301)
        verify(h, VECTOR_BODY, VECTOR_SECRET, now=inside)


def test_the_signature_covers_id_timestamp_and_body() -> None:
    secret = generate_secret()
    value = sign("msg_1", VECTOR_TIMESTAMP_S, b'{"a":1}', [secret])
    good = headers("msg_1", VECTOR_TIMESTAMP_S, value)
    verify(good, b'{"a":1}', secret, now=VECTOR_NOW)
    tampered = [
        (good, b'{"a":2}'),
        ({**good, "Webhook-Id": "msg_2"}, b'{"a":1}'),
        ({**good, "Webhook-Timestamp": str(VECTOR_TIMESTAMP_S + 1)}, b'{"a":1}'),
    ]
    for h, body in tampered:
        with pytest.raises(WebhookVerificationError):
            verify(h, body, secret, now=VECTOR_NOW)


@given(body=st.binary(max_size=512), msg_id=st.from_regex(r"[A-Za-z0-9_.-]{1,40}", fullmatch=True))
def test_sign_then_verify_round_trips(body: bytes, msg_id: str) -> None:
    secret = VECTOR_SECRET
    value = sign(msg_id, VECTOR_TIMESTAMP_S, body, [secret])
    verify(headers(msg_id, VECTOR_TIMESTAMP_S, value), body, secret, now=VECTOR_NOW)


def test_ids_that_would_break_the_header_are_refused() -> None:
    for bad in ("", "msg 1", "msg\r\nx-evil: 1", "m" * 257):
        with pytest.raises(ValueError):
            sign(bad, 1, b"{}", [VECTOR_SECRET])
