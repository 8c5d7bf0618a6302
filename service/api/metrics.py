"""Prometheus metrics: HTTP requests in-process; jobs, queue, workers and stage durations read from
Redis at scrape time (the workers write them there)."""

from __future__ import annotations

import time

from fastapi import FastAPI, Response
from prometheus_client import (
    CONTENT_TYPE_LATEST,
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    generate_latest,
)
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily

REGISTRY = CollectorRegistry()
HTTP_REQUESTS = Counter(
    "meshtex_http_requests_total", "HTTP requests", ["method", "route", "status"], registry=REGISTRY
)
HTTP_LATENCY = Histogram(
    "meshtex_http_request_seconds",
    "HTTP request latency",
    ["method", "route"],
    registry=REGISTRY,
    buckets=(0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 10),
)
JOBS_SUBMITTED = Counter("meshtex_jobs_submitted_total", "Jobs accepted", ["kind"], registry=REGISTRY)
SSE_OPEN = Gauge("meshtex_sse_streams", "Open event streams", registry=REGISTRY)


class MetricsMiddleware:
    """Counts requests and their latency per route template (plain ASGI: cheap on the hot path)."""

    def __init__(self, app) -> None:
        self.app = app

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        status = {"code": 500}

        async def send_wrapper(message) -> None:
            if message["type"] == "http.response.start":
                status["code"] = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_wrapper)
        finally:
            path = getattr(scope.get("route"), "path", "unmatched")
            HTTP_REQUESTS.labels(scope["method"], path, str(status["code"])).inc()
            HTTP_LATENCY.labels(scope["method"], path).observe(time.perf_counter() - start)


def install(app: FastAPI) -> None:
    app.add_middleware(MetricsMiddleware)


class _RedisCollector:
    def __init__(self, store, queue) -> None:
        self.store, self.queue = store, queue

    def collect(self):
        jobs = GaugeMetricFamily("meshtex_jobs", "Jobs by status", labels=["status"])
        for status, count in sorted(self.store.status_counts().items()):
            jobs.add_metric([status], max(0, count))
        yield jobs
        yield GaugeMetricFamily("meshtex_queue_depth", "Jobs waiting in the queue", value=self.queue.count)
        yield GaugeMetricFamily("meshtex_workers", "Live workers", value=len(self.store.live_workers()))
        seconds = CounterMetricFamily(
            "meshtex_stage_seconds", "Seconds spent per engine stage", labels=["stage"]
        )
        runs = CounterMetricFamily("meshtex_stage_runs", "Completed engine stages", labels=["stage"])
        totals, counts = self.store.stage_totals()
        for stage, total in sorted(totals.items()):
            seconds.add_metric([stage], total)
        for stage, count in sorted(counts.items()):
            runs.add_metric([stage], float(count))
        yield seconds
        yield runs


def render(store, queue) -> Response:
    registry = CollectorRegistry()
    registry.register(_RedisCollector(store, queue))
    body = generate_latest(REGISTRY) + generate_latest(registry)
    return Response(body, media_type=CONTENT_TYPE_LATEST)
