"""Prometheus metrics of one app (its own registry, so several apps in one process don't clash)."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

from hybrid_agent.contracts import PlannerCall

# Buckets in seconds, dense around the act path's targets (p50 <= 3 ms, p99 <= 10 ms).
LATENCY_BUCKETS = (
    0.0005,
    0.001,
    0.002,
    0.003,
    0.005,
    0.0075,
    0.01,
    0.025,
    0.05,
    0.1,
    0.25,
    0.5,
    1.0,
    2.5,
    5.0,
    10.0,
)


class Metrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        self.request_latency = Histogram(
            "hybrid_agent_http_request_duration_seconds",
            "HTTP request latency, by method, route template and status code.",
            ["method", "route", "status"],
            buckets=LATENCY_BUCKETS,
            registry=self.registry,
        )
        self.act_latency = Histogram(
            "hybrid_agent_act_duration_seconds",
            "Executor action selection inside a session (excluding HTTP), by model.",
            ["model"],
            buckets=LATENCY_BUCKETS,
            registry=self.registry,
        )
        self.act_batch_size = Histogram(
            "hybrid_agent_act_batch_size",
            "Act requests answered by one forward of the act batcher.",
            buckets=(1, 2, 4, 8, 16, 32, 64, 128, 256, 512, 1024),
            registry=self.registry,
        )
        self.act_inline = Counter(
            "hybrid_agent_act_inline_total",
            "Act requests of batched models answered without the batcher (the session was alone).",
            registry=self.registry,
        )
        self.planner_calls = Counter(
            "hybrid_agent_planner_calls_total",
            "Planner calls by backend, capability and outcome (ok, repaired, fallback).",
            ["backend", "capability", "outcome"],
            registry=self.registry,
        )
        self.episodes = Counter(
            "hybrid_agent_episodes_total",
            "Episodes finished, by final status.",
            ["status"],
            registry=self.registry,
        )
        self.sessions_open = Gauge(
            "hybrid_agent_sessions_open",
            "Stepping sessions currently open.",
            registry=self.registry,
        )

    def count_planner_call(self, call: PlannerCall) -> None:
        self.planner_calls.labels(call.backend, call.capability, call.outcome).inc()

    def count_episode(self, status: str) -> None:
        self.episodes.labels(status).inc()
