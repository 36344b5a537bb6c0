"""When to try a failed webhook message again, and when to stop.

Exponential backoff with jitter (the "equal jitter" of Brooker, "Exponential Backoff And
Jitter", AWS Architecture Blog, 2015, generalised): the n-th retry waits a random time in
``[(1 - jitter_fraction) * c_n, c_n]`` with ``c_n = min(max_delay_s, base_delay_s *
growth_factor ** (n - 1))``. jitter_fraction = 1 is full jitter. The default keeps half of each
delay fixed, because full jitter can retry an alarm within milliseconds of a failure and makes
the span of the schedule anyone's guess, while half still spreads receivers' recoveries.

Default schedule (RetryPolicy()): 10 attempts. Ceilings of the waits before attempts 2..10:
1 min, 3 min, 9 min, 27 min, 81 min, 4 h 3 min, 6 h, 6 h, 6 h (24 h 4 min in all), so the last
attempt comes between ~12 h and ~24 h after the first. The message is abandoned after the
10th attempt or once 26 h have passed since the first. A 429 or 503 with Retry-After is
honoured instead of the backoff, bounded to [1 s, 6 h].

Pure functions of their arguments (plus the rng passed in): the worker stores the attempt
count and the first attempt's time in the outbox row and schedules the next try with the
returned delay, so tests never sleep.
"""

from __future__ import annotations

import random
from dataclasses import dataclass
from datetime import UTC, datetime
from email.utils import parsedate_to_datetime


@dataclass(frozen=True)
class RetryPolicy:
    """Backoff parameters; the defaults give the schedule in the module docstring."""

    base_delay_s: float = 60.0
    growth_factor: float = 3.0
    max_delay_s: float = 6 * 3600.0
    """Cap of a single wait (before jitter)."""
    jitter_fraction: float = 0.5
    """Share of each wait that is random: 0 none, 1 full jitter."""
    max_attempts: int = 10
    """Attempts in all, the first included."""
    give_up_after_s: float = 26 * 3600.0
    """No attempt starts later than this after the first one."""
    min_retry_after_s: float = 1.0
    max_retry_after_s: float = 6 * 3600.0
    """A receiver's Retry-After is obeyed within these bounds."""

    def __post_init__(self) -> None:
        if not 0.0 <= self.jitter_fraction <= 1.0:
            raise ValueError("jitter_fraction must lie in [0, 1]")
        if self.base_delay_s <= 0 or self.growth_factor < 1 or self.max_delay_s < self.base_delay_s:
            raise ValueError("need base_delay_s > 0, growth_factor >= 1, max_delay_s >= base")
        if self.max_attempts < 1 or self.min_retry_after_s > self.max_retry_after_s:
            raise ValueError("need max_attempts >= 1 and min_retry_after_s <= max_retry_after_s")


DEFAULT_RETRY_POLICY = RetryPolicy()
_RNG = random.Random()


def backoff_ceiling_s(attempt_number: int, policy: RetryPolicy = DEFAULT_RETRY_POLICY) -> float:
    """c_n: the longest wait after ``attempt_number`` failed attempts (1 = after the first)."""
    if attempt_number < 1:
        raise ValueError("attempt_number counts attempts made, starting at 1")
    # min() before the power would overflow for large attempt numbers.
    exponent = min(attempt_number - 1, 64)
    return min(policy.max_delay_s, policy.base_delay_s * policy.growth_factor**exponent)


def next_attempt_delay_s(
    attempt_number: int,
    retry_after_s: float | None = None,
    *,
    rng: random.Random | None = None,
    policy: RetryPolicy = DEFAULT_RETRY_POLICY,
) -> float:
    """Seconds to wait before the next attempt, after ``attempt_number`` failed attempts.

    retry_after_s: the receiver's Retry-After (seconds), when it sent one; it replaces the
        backoff, bounded to [min_retry_after_s, max_retry_after_s].
    rng: source of the jitter (seed one in tests).
    """
    if retry_after_s is not None:
        return min(max(retry_after_s, policy.min_retry_after_s), policy.max_retry_after_s)
    ceiling = backoff_ceiling_s(attempt_number, policy)
    return ceiling * (1.0 - policy.jitter_fraction * (rng or _RNG).random())


def should_give_up(
    attempt_number: int,
    first_attempt_at: datetime,
    now: datetime,
    *,
    policy: RetryPolicy = DEFAULT_RETRY_POLICY,
) -> bool:
    """True when a message that failed ``attempt_number`` times must not be tried again."""
    elapsed_s = (now - first_attempt_at).total_seconds()
    return attempt_number >= policy.max_attempts or elapsed_s >= policy.give_up_after_s


def parse_retry_after(value: str | None, now: datetime) -> float | None:
    """A Retry-After header (RFC 9110 10.2.3) as seconds from ``now``; None when absent/invalid.

    value: delay-seconds ("120") or an HTTP-date ("Wed, 21 Oct 2026 07:28:00 GMT"); a date in
        the past gives 0.
    now: the clock the date is measured against (timezone-aware).
    """
    if value is None:
        return None
    text = value.strip()
    if text.isascii() and text.isdigit():
        return float(text)
    try:
        moment = parsedate_to_datetime(text)
    except (TypeError, ValueError, IndexError):
        return None
    if moment.tzinfo is None:
        # HTTP dates are always GMT; parsedate_to_datetime leaves the "-0000" form naive.
        moment = moment.replace(tzinfo=UTC)
    return max(0.0, (moment - now).total_seconds())
