"""Prometheus metrics of one app instance (its own registry, so several apps in one process never collide)."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest

from apivot_client.models import Usage

LATENCY_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30, 60, 120, 300)


class ServiceMetrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        self.requests = Counter(
            "apivot_requests",
            "HTTP requests by route, planner (plan routes) and status code.",
            ["route", "planner", "status"],
            registry=self.registry,
        )
        self.plan_seconds = Histogram(
            "apivot_plan_seconds",
            "Wall time of successful plan calls, arrival to response.",
            ["planner"],
            buckets=LATENCY_BUCKETS,
            registry=self.registry,
        )
        self.queue_seconds = Histogram(
            "apivot_queue_seconds",
            "Time plan calls waited for their planner's worker.",
            ["planner"],
            buckets=LATENCY_BUCKETS,
            registry=self.registry,
        )
        self.tokens = Counter(
            "apivot_tokens",
            "Tokens of successful plan calls by kind (the response's usage fields).",
            ["planner", "kind"],
            registry=self.registry,
        )
        self.in_flight = Gauge(
            "apivot_in_flight",
            "Plan calls admitted to a planner (running or waiting).",
            ["planner"],
            registry=self.registry,
        )

    def observe_plan(self, planner: str, usage: Usage, total_s: float, queue_s: float) -> None:
        self.plan_seconds.labels(planner).observe(total_s)
        self.queue_seconds.labels(planner).observe(queue_s)
        for kind, count in usage.model_dump().items():
            if count:
                self.tokens.labels(planner, kind).inc(count)

    def exposition(self) -> bytes:
        return generate_latest(self.registry)
