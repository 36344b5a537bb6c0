"""One delivery attempt of one webhook message: guard, sign, POST, classify.

``deliver`` never raises for anything the receiver or the network does: every attempt comes
back as a DeliveryAttempt for the delivery log, and its outcome tells the worker what to do
next (done, schedule a retry, disable the endpoint, or stop and tell an admin). It raises
ValueError only for the caller's mistakes (unknown event type, bad secret, naive datetime).
"""

from __future__ import annotations

import asyncio
import ssl
import time
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from enum import StrEnum
from typing import Any

import httpx

from backend.alarms.webhooks.events import encode_body
from backend.alarms.webhooks.retry import parse_retry_after
from backend.alarms.webhooks.signing import sign
from backend.alarms.webhooks.ssrf import (
    DEFAULT_PORTS,
    ResolvedTarget,
    Resolver,
    UnsafeWebhookURL,
    check_url,
    system_resolver,
)

USER_AGENT = "TubeWatch-Webhooks/1"
_READ_LIMIT_BYTES = 4096
"""How much of a response body is read: enough for the log excerpt, not a download."""
EXCERPT_CHARS = 500


class DeliveryOutcome(StrEnum):
    """What an attempt means for the message and its endpoint."""

    DELIVERED = "delivered"
    """2xx: done."""
    RETRY = "retry"
    """Network error, timeout, 3xx, 4xx other than 410, 5xx: try again later."""
    DISABLED = "disabled"
    """410 Gone: the receiver asks for no more deliveries; disable the endpoint."""
    REJECTED = "rejected"
    """Not sent: the URL is invalid or refused by the SSRF guard; an admin must fix it."""


@dataclass(frozen=True)
class DeliveryAttempt:
    """The record of one attempt, as kept in the endpoint's delivery log.

    msg_id: the message's webhook-id (the same on every attempt of the message).
    outcome: see DeliveryOutcome.
    attempted_at: the attempt's clock, also sent as webhook-timestamp (UTC).
    status_code: the HTTP status, or None when no response came (timeout, refused, ...).
    error: why the attempt failed, for people; None when delivered.
    duration_s: wall time of the attempt, resolution included, seconds.
    response_excerpt: the start of the response body (at most EXCERPT_CHARS characters).
    retry_after_s: the receiver's Retry-After on 429/503, seconds from attempted_at.
    connected_address: the checked address the request went to, when it got that far.
    """

    msg_id: str
    outcome: DeliveryOutcome
    attempted_at: datetime
    status_code: int | None
    error: str | None
    duration_s: float
    response_excerpt: str
    retry_after_s: float | None
    connected_address: str | None


@dataclass(frozen=True)
class _Response:
    status_code: int
    excerpt: bytes
    retry_after: str | None
    location: str | None


def _host_header(target: ResolvedTarget) -> str:
    host = f"[{target.host}]" if ":" in target.host else target.host
    if target.port != DEFAULT_PORTS[target.scheme]:
        host = f"{host}:{target.port}"
    return host


async def _post(
    target: ResolvedTarget,
    headers: dict[str, str],
    body: bytes,
    timeout_s: float,
    tls_verify: ssl.SSLContext | bool,
) -> _Response:
    # The request goes to the checked address, not to the name (no second lookup that a
    # rebinding DNS server could answer differently); the Host header and the TLS server
    # name (SNI, and the name the certificate is checked against) stay the URL's host.
    url = httpx.URL(target.url).copy_with(host=str(target.connect_address))
    extensions: dict[str, Any] = {}
    if target.scheme == "https" and not target.host_is_address:
        extensions["sni_hostname"] = target.host
    headers = {**headers, "host": _host_header(target)}
    # httpx's timeouts bound each phase (connect, each read); the deadline bounds the whole
    # attempt, so a receiver that trickles its answer cannot hold the worker.
    deadline = asyncio.get_running_loop().time() + timeout_s
    async with httpx.AsyncClient(
        timeout=httpx.Timeout(timeout_s),
        follow_redirects=False,
        trust_env=False,  # no proxy from the environment: it would do its own lookup
        verify=tls_verify,
    ) as client:
        request = client.build_request(
            "POST", url, content=body, headers=headers, extensions=extensions
        )
        async with asyncio.timeout_at(deadline):
            response = await client.send(request, stream=True)
        excerpt = bytearray()
        try:
            async with asyncio.timeout_at(deadline):
                async for chunk in response.aiter_raw():
                    excerpt += chunk
                    if len(excerpt) >= _READ_LIMIT_BYTES:
                        break
        except (TimeoutError, httpx.HTTPError):
            # The status is what counts (a 2xx means the receiver has the message); a body
            # that is slow or cut short only shortens the excerpt.
            pass
        finally:
            await response.aclose()
        return _Response(
            status_code=response.status_code,
            excerpt=bytes(excerpt),
            retry_after=response.headers.get("retry-after"),
            location=response.headers.get("location"),
        )


def deliver(
    endpoint_url: str,
    secrets: Sequence[str],
    msg_id: str,
    event_type: str,
    data: Mapping[str, Any],
    *,
    timeout_s: float,
    allowed_hosts: Collection[str],
    now: datetime | None = None,
    occurred_at: datetime | None = None,
    resolve: Resolver = system_resolver,
    tls_verify: ssl.SSLContext | bool = True,
) -> DeliveryAttempt:
    """Make one attempt to deliver a message to an endpoint (synchronous; for the worker).

    endpoint_url: the endpoint's URL, checked by the SSRF guard on every attempt.
    secrets: the endpoint's secrets, current first; one signature is sent per secret.
    msg_id: the message's webhook-id, created with the message and reused on every retry.
    event_type: "alarm.raised", "alarm.cleared" or "comparison.failed".
    data: the event's ``data`` object (see AlarmEventData.as_data).
    timeout_s: bound on the whole attempt (resolve + connect + send + read), seconds.
    allowed_hosts: TUBEWATCH_WEBHOOK_ALLOWED_HOSTS, parsed (see ssrf.parse_allowed_hosts).
    now: the attempt's clock, sent as webhook-timestamp; the system clock when None.
    occurred_at: when the event happened, the body's "timestamp"; ``now`` when None. Pass the
        outbox row's time so that every attempt sends the same body.
    resolve: host name -> addresses (tests resolve names to loopback without DNS).
    tls_verify: httpx's ``verify``: True (system CAs), or an SSLContext for a private CA.

    Runs its own event loop (asyncio.run), so it must not be called from async code.
    """
    started = time.monotonic()
    attempted_at = now or datetime.now(UTC)
    if attempted_at.tzinfo is None:
        raise ValueError("now must be timezone-aware (UTC)")
    body = encode_body(event_type, occurred_at or attempted_at, data)
    headers = {
        "content-type": "application/json",
        "user-agent": USER_AGENT,
        # A compressed answer would be inflated before the read limit applies.
        "accept-encoding": "identity",
        "webhook-id": msg_id,
        "webhook-timestamp": str(int(attempted_at.timestamp())),
        "webhook-signature": sign(msg_id, int(attempted_at.timestamp()), body, secrets),
    }

    def record(
        outcome: DeliveryOutcome,
        error: str | None,
        response: _Response | None = None,
        address: str | None = None,
        retry_after_s: float | None = None,
    ) -> DeliveryAttempt:
        return DeliveryAttempt(
            msg_id=msg_id,
            outcome=outcome,
            attempted_at=attempted_at,
            status_code=None if response is None else response.status_code,
            error=error,
            duration_s=time.monotonic() - started,
            response_excerpt=""
            if response is None
            else response.excerpt.decode("utf-8", "replace")[:EXCERPT_CHARS],
            retry_after_s=retry_after_s,
            connected_address=address,
        )

    try:
        target = check_url(
            endpoint_url, allowed_hosts, resolve=resolve, resolve_timeout_s=timeout_s
        )
    except UnsafeWebhookURL as exc:
        outcome = DeliveryOutcome.RETRY if exc.retryable else DeliveryOutcome.REJECTED
        return record(outcome, f"not sent: {exc.reason}")
    address = str(target.connect_address)
    remaining_s = timeout_s - (time.monotonic() - started)
    try:
        if remaining_s <= 0:
            raise TimeoutError
        response = asyncio.run(_post(target, headers, body, remaining_s, tls_verify))
    except (TimeoutError, httpx.TimeoutException):
        return record(DeliveryOutcome.RETRY, f"timed out after {timeout_s:g} s", address=address)
    except httpx.InvalidURL as exc:
        return record(DeliveryOutcome.REJECTED, f"not sent: {exc}", address=address)
    except (httpx.HTTPError, OSError) as exc:
        error = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
        return record(DeliveryOutcome.RETRY, error, address=address)

    status = response.status_code
    if 200 <= status < 300:
        return record(DeliveryOutcome.DELIVERED, None, response, address)
    if status == 410:
        return record(
            DeliveryOutcome.DISABLED, "410 Gone: the receiver asks for no more", response, address
        )
    retry_after_s = None
    if status in (429, 503):
        retry_after_s = parse_retry_after(response.retry_after, attempted_at)
    if 300 <= status < 400:
        error = f"HTTP {status} redirect to {response.location!r} not followed"
    else:
        error = f"HTTP {status}"
    return record(DeliveryOutcome.RETRY, error, response, address, retry_after_s)
