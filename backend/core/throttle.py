"""Counting requests per key in fixed windows: rate limits, failed-auth throttling.

One counter per (name, key, window): ``hit`` adds to it and says how long to wait when the
limit is passed. Counters live in Redis when the deployment has one (every API process then
shares them), else in this process. A Redis that does not answer makes the limiter count in the
process for a while instead: a broker outage must not turn every request into an error.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from typing import Any

log = logging.getLogger(__name__)

REDIS_RETRY_S = 5.0
"""After a Redis error, count in the process this long before trying Redis again."""


class Limiter:
    """Fixed-window counters, in Redis (``redis_url``) or in this process."""

    def __init__(self, redis_url: str | None = None, key_prefix: str = "") -> None:
        self._redis: Any = None
        if redis_url:
            import redis

            self._redis = redis.Redis.from_url(
                redis_url, socket_timeout=0.5, socket_connect_timeout=0.5
            )
        self._prefix = f"{key_prefix}tw:limit:"
        self._counts: dict[tuple[str, str, int], int] = {}
        self._lock = threading.Lock()
        self._redis_down_until = 0.0

    def _window(self, window_s: float) -> tuple[int, float]:
        now = time.time()
        index = int(now // window_s)
        return index, (index + 1) * window_s - now

    def _add(self, name: str, key: str, window_s: float, cost: int) -> tuple[int, float]:
        index, left = self._window(window_s)
        if self._redis is not None and time.monotonic() >= self._redis_down_until:
            redis_key = f"{self._prefix}{name}:{key}:{index}"
            try:
                pipe = self._redis.pipeline()
                pipe.incrby(redis_key, cost)
                pipe.expire(redis_key, math.ceil(window_s) + 1)
                count, _ = pipe.execute()
                return int(count), left
            except Exception:
                log.warning("rate limiter: Redis unreachable, counting in the process")
                self._redis_down_until = time.monotonic() + REDIS_RETRY_S
        with self._lock:
            if len(self._counts) > 100_000:  # old windows: drop them all
                self._counts = {k: v for k, v in self._counts.items() if k[2] >= index}
            slot = (name, key, index)
            self._counts[slot] = self._counts.get(slot, 0) + cost
            return self._counts[slot], left

    def hit(self, name: str, key: str, limit: int, window_s: float, cost: int = 1) -> float | None:
        """Count ``cost`` for ``key``; None while within ``limit``, else the seconds to wait."""
        count, left = self._add(name, key, window_s, cost)
        return None if count <= limit else max(left, 1.0)

    def seconds_left(self, window_s: float) -> float:
        """Until the current window of ``window_s`` ends."""
        return self._window(window_s)[1]

    def used(self, name: str, key: str, window_s: float) -> int:
        """The count of ``key`` in the current window (adds nothing)."""
        return self._add(name, key, window_s, 0)[0]

    def close(self) -> None:
        if self._redis is not None:
            self._redis.close()
