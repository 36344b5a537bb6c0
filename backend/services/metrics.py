"""Prometheus metrics of the API, on one registry per app (tests build many apps in one process).

Counted in this process: requests and their latencies per route (``observe_request``, called by
the access middleware that times each request once for its log line and these), and the mover
streams this process holds (``StreamMetrics``: a stream lives in the process that holds its
connection). Read from the database at each scrape, so every API process reports what all the
workers did: the comparisons (by status: the queue; the oldest one's wait, their durations and
their stages') and the webhook deliveries (messages by status, attempts by outcome, the latency
from the event to its delivery, the oldest pending message's age).
"""

from __future__ import annotations

from bisect import bisect_left
from collections import defaultdict
from collections.abc import Iterable, Iterator
from datetime import datetime
from typing import Any

import sqlalchemy as sa
from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram
from prometheus_client.core import (
    CounterMetricFamily,
    GaugeMetricFamily,
    HistogramMetricFamily,
    Metric,
    SummaryMetricFamily,
)
from prometheus_client.registry import Collector

from backend.alarms.models import WebhookAttempt, WebhookMessage
from backend.core.context import ServiceContext
from backend.models import Comparison, utcnow
from tubewatch.scan.protocol import EndOfRunFrame, ErrorCode, Frame, OdometryFrame, ScanLineFrame

LATENCY_BUCKETS_S = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0)
DELIVERY_BUCKETS_S = (1.0, 5.0, 15.0, 60.0, 300.0, 900.0, 3600.0, 6 * 3600.0, 24 * 3600.0)
"""From an event to its webhook's delivery: seconds when the receiver answers, hours while the
retry schedule (up to 6 h apart) runs."""


class ApiMetrics:
    """The registry of one app and the series it counts itself."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        self.requests = Counter(
            "tubewatch_http_requests",
            "HTTP requests answered, by route template, method and status",
            ("method", "route", "status"),
            registry=self.registry,
        )
        self.latency = Histogram(
            "tubewatch_http_request_duration_seconds",
            "Time from a request's start to its answer's last byte, by route template",
            ("method", "route"),
            buckets=LATENCY_BUCKETS_S,
            registry=self.registry,
        )
        self.stream = StreamMetrics(self.registry)

    def observe_request(self, method: str, route: str, status: int, seconds: float) -> None:
        self.requests.labels(method, route, str(status)).inc()
        self.latency.labels(method, route).observe(seconds)

    def watch_database(self, ctx: ServiceContext) -> None:
        """Read the comparisons and the webhook outbox of ``ctx``'s database at each scrape."""
        self.registry.register(ComparisonCollector(ctx))
        self.registry.register(DeliveryCollector(ctx))


class ComparisonCollector(Collector):
    """Comparisons by status, how long the oldest queued one has waited (the queue's depth is
    ``tubewatch_comparisons{status="queued"}``), the finished ones' durations, start to end,
    by outcome, and the stage durations (``timings_s``) of the done ones."""

    def __init__(self, ctx: ServiceContext) -> None:
        self.ctx = ctx

    def collect(self) -> Iterator[Metric]:
        by_status = GaugeMetricFamily(
            "tubewatch_comparisons", "Comparisons in the database, by status", labels=["status"]
        )
        stages = SummaryMetricFamily(
            "tubewatch_comparison_stage_seconds",
            "Durations of the finished comparisons' stages (the core's timings), by stage",
            labels=["stage"],
        )
        waiting = GaugeMetricFamily(
            "tubewatch_comparison_oldest_queued_seconds",
            "How long the oldest queued comparison has waited for a worker (0: none waits)",
        )
        durations = SummaryMetricFamily(
            "tubewatch_comparison_duration_seconds",
            "Finished comparisons from a worker's start to their end, by outcome",
            labels=["status"],
        )
        counts: dict[str, int] = defaultdict(int)
        sums: dict[str, float] = defaultdict(float)
        with self.ctx.sessions() as session:
            for status, n in session.execute(
                sa.select(Comparison.status, sa.func.count()).group_by(Comparison.status)
            ):
                by_status.add_metric([str(status)], float(n))
            oldest = session.scalar(
                sa.select(sa.func.min(Comparison.created_at)).where(Comparison.status == "queued")
            )
            waiting.add_metric([], max(0.0, (utcnow() - oldest).total_seconds()) if oldest else 0)
            for status in ("done", "failed"):
                n_done, total_s = 0, 0.0
                for started, finished in session.execute(
                    sa.select(Comparison.started_at, Comparison.finished_at).where(
                        Comparison.status == status,
                        Comparison.started_at.is_not(None),
                        Comparison.finished_at.is_not(None),
                    )
                ):
                    if started is not None and finished is not None:  # so the query says
                        n_done += 1
                        total_s += max(0.0, (finished - started).total_seconds())
                durations.add_metric([status], count_value=n_done, sum_value=total_s)
            for (timings,) in session.execute(
                sa.select(Comparison.timings_s).where(Comparison.status == "done")
            ):
                for stage, seconds in _stage_seconds(timings):
                    counts[stage] += 1
                    sums[stage] += seconds
        for stage in sorted(counts):
            stages.add_metric([stage], count_value=counts[stage], sum_value=sums[stage])
        yield by_status
        yield waiting
        yield durations
        yield stages


def _stage_seconds(timings: Any) -> Iterator[tuple[str, float]]:
    if isinstance(timings, dict):
        for stage, seconds in timings.items():
            if isinstance(seconds, int | float) and seconds >= 0:
                yield str(stage), float(seconds)


class DeliveryCollector(Collector):
    """The webhook outbox as the workers left it: messages by endpoint and status (``failed``:
    given up; the retry backlog is ``pending``), attempts by endpoint and outcome (delivered;
    retry: a failed attempt to be repeated, or the last one before giving up; disabled: 410;
    rejected: a refused URL), the delivered messages' latency from the event (an alarm raised
    or cleared, a comparison failed) to the receiver's 2xx, and how long the oldest pending
    message has waited since its event. Endpoints are few (an admin registers each), so their
    ids are labels: an operator sees which control room does not answer."""

    def __init__(self, ctx: ServiceContext) -> None:
        self.ctx = ctx

    def collect(self) -> Iterator[Metric]:
        messages = GaugeMetricFamily(
            "tubewatch_webhook_messages",
            "Webhook messages in the outbox, by endpoint and status (failed: given up)",
            labels=["endpoint", "status"],
        )
        attempts = CounterMetricFamily(
            "tubewatch_webhook_attempts",
            "Webhook delivery attempts recorded, by endpoint and outcome",
            labels=["endpoint", "outcome"],
        )
        latency = HistogramMetricFamily(
            "tubewatch_webhook_delivery_latency_seconds",
            "Delivered webhook messages, from their event to the receiver's 2xx, by event type",
            labels=["event_type"],
        )
        oldest = GaugeMetricFamily(
            "tubewatch_webhook_oldest_pending_seconds",
            "How long the oldest pending webhook message has waited since its event (0: none)",
        )
        now = utcnow()
        by_event: dict[str, list[float]] = defaultdict(list)
        with self.ctx.sessions() as session:
            for endpoint_id, status, n in session.execute(
                sa.select(WebhookMessage.endpoint_id, WebhookMessage.status, sa.func.count())
                .group_by(WebhookMessage.endpoint_id, WebhookMessage.status)
                .order_by(WebhookMessage.endpoint_id, WebhookMessage.status)
            ):
                messages.add_metric([str(endpoint_id), str(status)], float(n))
            for endpoint_id, outcome, n in session.execute(
                sa.select(WebhookAttempt.endpoint_id, WebhookAttempt.outcome, sa.func.count())
                .group_by(WebhookAttempt.endpoint_id, WebhookAttempt.outcome)
                .order_by(WebhookAttempt.endpoint_id, WebhookAttempt.outcome)
            ):
                attempts.add_metric([str(endpoint_id), str(outcome)], float(n))
            for event_type, occurred, delivered in session.execute(
                sa.select(
                    WebhookMessage.event_type,
                    WebhookMessage.occurred_at,
                    WebhookMessage.delivered_at,
                ).where(
                    WebhookMessage.status == "delivered", WebhookMessage.delivered_at.is_not(None)
                )
            ):
                by_event[str(event_type)].append(_seconds_between(occurred, delivered))
            waiting = session.scalar(
                sa.select(sa.func.min(WebhookMessage.occurred_at)).where(
                    WebhookMessage.status == "pending"
                )
            )
        for event_type in sorted(by_event):
            buckets, total = _histogram(by_event[event_type], DELIVERY_BUCKETS_S)
            latency.add_metric([event_type], buckets, total)
        oldest.add_metric([], _seconds_between(waiting, now) if waiting else 0.0)
        yield messages
        yield attempts
        yield latency
        yield oldest


def _seconds_between(start: datetime | None, end: datetime | None) -> float:
    if start is None or end is None:
        return 0.0
    return max(0.0, (end - start).total_seconds())


def _histogram(
    values: list[float], bounds: tuple[float, ...]
) -> tuple[list[tuple[str, float]], float]:
    """Cumulative buckets (Prometheus' ``le``, +Inf last) of ``values`` and their sum."""
    counts = [0] * (len(bounds) + 1)
    for value in values:
        counts[bisect_left(bounds, value)] += 1  # le: a value on a bound falls in its bucket
    cumulative, running = [], 0
    for bound, n in zip((*map(str, bounds), "+Inf"), counts, strict=True):
        running += n
        cumulative.append((bound, float(running)))
    return cumulative, sum(values)


_FRAME_KINDS: dict[type, str] = {
    ScanLineFrame: "scan_line",
    OdometryFrame: "odometry",
    EndOfRunFrame: "end_of_run",
}


class StreamMetrics:
    """The mover streams of one API process: runs connected now (a WebSocket or a bag
    replay), what their connections brought (frames by kind, the beams of the scan lines,
    bytes: what was journalled, so a resend of a frame already stored is not counted twice),
    segments cut (stored as a new scan, partial so not stored, or failed to store), refusals by
    the ERROR frame's code, and resumes (a connection to a run that already had frames stored).

    Without a registry the series go to one of their own that nobody scrapes (a run registry
    made outside an app: benchmarks, tests)."""

    def __init__(self, registry: CollectorRegistry | None = None) -> None:
        registry = registry if registry is not None else CollectorRegistry()
        self.active_runs = Gauge(
            "tubewatch_stream_active_runs",
            "Mover runs connected to this API process now (WebSocket or bag replay)",
            registry=registry,
        )
        self.frames = Counter(
            "tubewatch_stream_frames",
            "Mover frames journalled by this API process, by kind (resends not counted)",
            ("kind",),
            registry=registry,
        )
        self.points = Counter(
            "tubewatch_stream_points",
            "Beams (range readings, valid or not) of the scan lines journalled",
            registry=registry,
        )
        self.bytes = Counter(
            "tubewatch_stream_bytes",
            "Bytes of the mover frames journalled (the frames as sent)",
            registry=registry,
        )
        self.segments = Counter(
            "tubewatch_stream_segments",
            "Segments cut from mover runs, by outcome: stored (a new scan), partial (not "
            "stored), failed (storing failed; retried on the run's next connection)",
            ("outcome",),
            registry=registry,
        )
        self.refusals = Counter(
            "tubewatch_stream_refusals",
            "Mover streams and bag replays refused or stopped, by the ERROR frame's code",
            ("code",),
            registry=registry,
        )
        self.resumes = Counter(
            "tubewatch_stream_resumes",
            "Connections that resumed a run after some of its frames were stored",
            registry=registry,
        )

    def journalled(self, raw: Iterable[bytes], frames: Iterable[Frame]) -> None:
        """Count a batch once it is in the journal."""
        self.bytes.inc(sum(len(r) for r in raw))
        kinds: dict[str, int] = defaultdict(int)
        beams = 0
        for frame in frames:
            kinds[_FRAME_KINDS.get(type(frame), type(frame).__name__)] += 1
            if isinstance(frame, ScanLineFrame):
                beams += len(frame.line.ranges_m)
        for kind, n in kinds.items():
            self.frames.labels(kind).inc(n)
        self.points.inc(beams)

    def refused(self, code: ErrorCode) -> None:
        self.refusals.labels(code.name).inc()
