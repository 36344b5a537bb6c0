"""The receiver's verifier printed in README.md, run against real deliveries.

The Python block between the webhooks-verifier markers is executed as it stands, so the README
cannot drift from what the sender does.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Iterator
from datetime import UTC, datetime, timedelta
from pathlib import Path

import pytest

from backend.alarms.webhooks import DeliveryOutcome, deliver, generate_secret, new_message_id, sign
from tests.backend.test_webhooks_delivery import DATA, Received, Receiver

README = Path(__file__).resolve().parents[2] / "README.md"
Verifier = Callable[..., str]


@pytest.fixture(scope="module")
def readme_verifier() -> Verifier:
    text = README.read_text(encoding="utf-8")
    section = text.split("<!-- webhooks-verifier:start -->")[1].split("<!-- webhooks-verifier:end")[
        0
    ]
    blocks = re.findall(r"```python\n(.*?)```", section, flags=re.DOTALL)
    assert len(blocks) == 1, "the README section should hold exactly one python block"
    assert re.findall(r"^(?:import|from) (\w+)", blocks[0], flags=re.M) == [
        "base64",
        "hashlib",
        "hmac",
        "time",
    ], "the verifier must need only the standard library"
    namespace: dict[str, object] = {}
    exec(compile(blocks[0], "README.md (webhooks verifier)", "exec"), namespace)  # noqa: S102
    verifier = namespace["verify_tubewatch_webhook"]
    assert callable(verifier)
    return verifier  # type: ignore[return-value]


@pytest.fixture
def receiver() -> Iterator[Receiver]:
    with Receiver() as r:
        yield r


def delivered(receiver: Receiver, secrets: list[str], **kwargs: object) -> Received:
    attempt = deliver(
        receiver.url("/ok"),
        secrets,
        new_message_id(),
        "alarm.raised",
        DATA,
        timeout_s=0.3,
        allowed_hosts={"127.0.0.1"},
        **kwargs,  # type: ignore[arg-type]
    )
    assert attempt.outcome is DeliveryOutcome.DELIVERED, attempt.error
    return receiver.received[-1]


def test_it_accepts_a_real_delivery(readme_verifier: Verifier, receiver: Receiver) -> None:
    secret = generate_secret()
    got = delivered(receiver, [secret])
    assert readme_verifier(got.headers, got.body, secret) == got.headers["webhook-id"]
    # Header names in the case a framework may give them.
    title_case = {k.title(): v for k, v in got.headers.items()}
    assert readme_verifier(title_case, got.body, secret) == got.headers["webhook-id"]


def test_it_accepts_either_secret_during_rotation(
    readme_verifier: Verifier, receiver: Receiver
) -> None:
    old, new = generate_secret(), generate_secret()
    got = delivered(receiver, [new, old])
    assert readme_verifier(got.headers, got.body, old) == got.headers["webhook-id"]
    assert readme_verifier(got.headers, got.body, new) == got.headers["webhook-id"]


def test_it_rejects_a_tampered_body(readme_verifier: Verifier, receiver: Receiver) -> None:
    secret = generate_secret()
    got = delivered(receiver, [secret])
    with pytest.raises(ValueError, match="signature"):
        readme_verifier(got.headers, got.body.replace(b"critical", b"warning"), secret)


def test_it_rejects_a_wrong_secret(readme_verifier: Verifier, receiver: Receiver) -> None:
    got = delivered(receiver, [generate_secret()])
    with pytest.raises(ValueError, match="signature"):
        readme_verifier(got.headers, got.body, generate_secret())


def test_it_rejects_stale_and_future_timestamps(
    readme_verifier: Verifier, receiver: Receiver
) -> None:
    secret = generate_secret()
    for shift in (timedelta(minutes=-10), timedelta(minutes=10)):
        got = delivered(receiver, [secret], now=datetime.now(UTC) + shift)
        with pytest.raises(ValueError, match="recent"):
            readme_verifier(got.headers, got.body, secret)


def test_it_rejects_missing_headers_and_replayed_signatures(
    readme_verifier: Verifier, receiver: Receiver
) -> None:
    secret = generate_secret()
    got = delivered(receiver, [secret])
    for name in ("webhook-id", "webhook-timestamp", "webhook-signature"):
        partial = {k: v for k, v in got.headers.items() if k != name}
        with pytest.raises(ValueError, match="missing"):
            readme_verifier(partial, got.body, secret)
    # A genuine signature moved to another id (or a fresh timestamp) no longer matches.
    moved = {**got.headers, "webhook-id": new_message_id()}
    with pytest.raises(ValueError, match="signature"):
        readme_verifier(moved, got.body, secret)
    now_s = int(datetime.now(UTC).timestamp())
    fresh = {**got.headers, "webhook-timestamp": str(now_s + 1)}
    with pytest.raises(ValueError, match="signature"):
        readme_verifier(fresh, got.body, secret)
    # ... while sign() for that id and timestamp gives one the verifier accepts.
    resigned = {**fresh, "webhook-signature": sign(got.headers["webhook-id"], now_s + 1,
                                                   got.body, [secret])}  # fmt: skip
    assert readme_verifier(resigned, got.body, secret) == got.headers["webhook-id"]
