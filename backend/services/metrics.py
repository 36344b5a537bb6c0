"""Prometheus metrics of the API: requests and their latencies per route (counted in this
process), and the comparisons in the database: by status (the queue), the oldest one's wait,
their durations and their stages' (read at scrape, so every API process reports what all the
workers did)."""

from __future__ import annotations

import time
from collections import defaultdict
from collections.abc import Iterator
from typing import Any

import sqlalchemy as sa
from prometheus_client import CollectorRegistry, Counter, Histogram
from prometheus_client.core import GaugeMetricFamily, Metric, SummaryMetricFamily
from prometheus_client.registry import Collector
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from backend.core.context import ServiceContext
from backend.models import Comparison, utcnow

LATENCY_BUCKETS_S = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0)


class ApiMetrics:
    """One registry per app (tests build many apps in one process)."""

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

    def watch_comparisons(self, ctx: ServiceContext) -> None:
        self.registry.register(ComparisonCollector(ctx))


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


class RequestMetrics:
    """ASGI middleware: counts and times every HTTP request under its route template (an
    unmatched path is ``unmatched``, so scanners cannot grow the label set)."""

    def __init__(self, app: ASGIApp, metrics: ApiMetrics) -> None:
        self.app, self.metrics = app, metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = time.perf_counter()
        status = 500

        async def send_status(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = int(message["status"])
            await send(message)

        try:
            await self.app(scope, receive, send_status)
        finally:
            template = route_template(scope)
            method = str(scope["method"])
            self.metrics.requests.labels(method, template, str(status)).inc()
            self.metrics.latency.labels(method, template).observe(time.perf_counter() - started)


def route_template(scope: Scope) -> str:
    """The matched route's template with the prefix of the router it is included by
    (``/api/v1`` + ``/tubes/{tube_id}``); a mount's path; else ``unmatched``."""
    path = getattr(scope.get("route"), "path", None)
    if not path:
        root = str(scope.get("root_path", "") or "")
        return root or "unmatched"
    depth = len(path.strip("/").split("/")) if path.strip("/") else 0
    parts = str(scope["path"]).rstrip("/").split("/")
    prefix = "/".join(parts[: len(parts) - depth]) if depth else str(scope["path"]).rstrip("/")
    return f"{prefix}{path}" if not path.startswith(prefix + "/") else path
