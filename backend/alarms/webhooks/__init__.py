"""Webhook delivery to control rooms, following the Standard Webhooks specification.

signing   secrets, the webhook-signature header, verification (what receivers do)
ssrf      which URLs may receive: resolve once, refuse internal addresses, pin the address
events    event types and the JSON body
delivery  one attempt: guard, sign, POST with a bounded time, classify the answer
retry     backoff with jitter, Retry-After, when to give up

No database here: the worker's outbox (one row per message, written in the alarm's
transaction) calls ``deliver`` and ``next_attempt_delay_s`` and records each DeliveryAttempt.
"""

from backend.alarms.webhooks.delivery import DeliveryAttempt, DeliveryOutcome, deliver
from backend.alarms.webhooks.events import AlarmEventData, EventType, encode_body
from backend.alarms.webhooks.retry import (
    DEFAULT_RETRY_POLICY,
    RetryPolicy,
    next_attempt_delay_s,
    parse_retry_after,
    should_give_up,
)
from backend.alarms.webhooks.signing import (
    VerifiedWebhook,
    WebhookVerificationError,
    generate_secret,
    new_message_id,
    sign,
    verify,
)
from backend.alarms.webhooks.ssrf import (
    ResolvedTarget,
    UnsafeWebhookURL,
    address_refusal,
    check_url,
    parse_allowed_hosts,
)

__all__ = [
    "DEFAULT_RETRY_POLICY",
    "AlarmEventData",
    "DeliveryAttempt",
    "DeliveryOutcome",
    "EventType",
    "ResolvedTarget",
    "RetryPolicy",
    "UnsafeWebhookURL",
    "VerifiedWebhook",
    "WebhookVerificationError",
    "address_refusal",
    "check_url",
    "deliver",
    "encode_body",
    "generate_secret",
    "new_message_id",
    "next_attempt_delay_s",
    "parse_allowed_hosts",
    "parse_retry_after",
    "should_give_up",
    "sign",
    "verify",
]
