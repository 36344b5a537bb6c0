"""The retry schedule: backoff with jitter, its span, Retry-After, giving up."""

from __future__ import annotations

import email.utils
import random
from datetime import UTC, datetime, timedelta

import pytest

from backend.alarms.webhooks import (
    DEFAULT_RETRY_POLICY,
    RetryPolicy,
    next_attempt_delay_s,
    parse_retry_after,
    should_give_up,
)
from backend.alarms.webhooks.retry import backoff_ceiling_s

HOUR_S = 3600.0
T0 = datetime(2026, 3, 1, 12, tzinfo=UTC)


def test_the_default_ceilings_are_the_documented_schedule() -> None:
    ceilings = [backoff_ceiling_s(n) for n in range(1, 10)]
    minutes = [60, 180, 540, 1620, 4860, 14580, 21600, 21600, 21600]
    assert ceilings == [float(m) for m in minutes]
    assert sum(ceilings) / HOUR_S == pytest.approx(24.07, abs=0.01)


def test_delays_lie_in_the_jitter_band_and_really_vary() -> None:
    rng = random.Random(7)
    for n in range(1, 12):
        ceiling = backoff_ceiling_s(n)
        delays = [next_attempt_delay_s(n, rng=rng) for _ in range(200)]
        assert all(ceiling / 2 <= d <= ceiling for d in delays)
        assert max(delays) - min(delays) > 0.3 * ceiling  # jitter, not a fixed delay
        assert max(delays) <= 6 * HOUR_S


def test_full_jitter_and_no_jitter_are_the_ends_of_the_knob() -> None:
    full = RetryPolicy(jitter_fraction=1.0)
    none = RetryPolicy(jitter_fraction=0.0)
    rng = random.Random(1)
    assert min(next_attempt_delay_s(4, rng=rng, policy=full) for _ in range(500)) < 0.05 * 1620
    assert next_attempt_delay_s(4, rng=rng, policy=none) == 1620.0


@pytest.mark.parametrize("seed", range(20))
def test_a_message_failing_every_time_is_tried_10_times_over_12_to_24_hours(seed: int) -> None:
    rng = random.Random(seed)
    now, attempts = T0, 1
    while not should_give_up(attempts, T0, now):
        now += timedelta(seconds=next_attempt_delay_s(attempts, rng=rng))
        attempts += 1
    span_h = (now - T0).total_seconds() / HOUR_S
    assert attempts == DEFAULT_RETRY_POLICY.max_attempts == 10
    assert 12.0 <= span_h <= 24.1


def test_retry_after_replaces_the_backoff_within_bounds() -> None:
    assert next_attempt_delay_s(1, retry_after_s=120.0) == 120.0
    assert next_attempt_delay_s(9, retry_after_s=5.0) == 5.0
    assert next_attempt_delay_s(1, retry_after_s=0.0) == 1.0
    assert next_attempt_delay_s(1, retry_after_s=10 * 24 * HOUR_S) == 6 * HOUR_S


def test_giving_up_by_count_and_by_time() -> None:
    assert not should_give_up(1, T0, T0)
    assert not should_give_up(9, T0, T0 + timedelta(hours=20))
    assert should_give_up(10, T0, T0 + timedelta(hours=1))
    assert should_give_up(3, T0, T0 + timedelta(hours=26))
    short = RetryPolicy(max_attempts=3, give_up_after_s=60)
    assert should_give_up(3, T0, T0, policy=short)
    assert should_give_up(1, T0, T0 + timedelta(seconds=61), policy=short)


@pytest.mark.parametrize(
    ("value", "expected"),
    [
        ("120", 120.0),
        (" 7 ", 7.0),
        ("0", 0.0),
        (email.utils.format_datetime(T0 + timedelta(seconds=90), usegmt=True), 90.0),
        ("Sun, 01 Mar 2026 12:01:30 -0000", 90.0),
        (email.utils.format_datetime(T0 - timedelta(hours=1), usegmt=True), 0.0),
        ("-5", None),
        ("1.5", None),
        ("soon", None),
        ("", None),
        (None, None),
    ],
)
def test_retry_after_values(value: str | None, expected: float | None) -> None:
    assert parse_retry_after(value, T0) == expected


def test_policies_are_validated() -> None:
    for bad in (
        {"jitter_fraction": 1.5},
        {"base_delay_s": 0},
        {"max_delay_s": 1},
        {"max_attempts": 0},
        {"min_retry_after_s": 10, "max_retry_after_s": 5},
    ):
        with pytest.raises(ValueError):
            RetryPolicy(**bad)  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        next_attempt_delay_s(0)
