"""The field service's ``/metrics`` (Prometheus text format, one registry per app)."""

from __future__ import annotations

import time
from typing import Any

from prometheus_client import CONTENT_TYPE_LATEST as CONTENT_TYPE
from prometheus_client import (
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    disable_created_metrics,
    generate_latest,
)

__all__ = ["CONTENT_TYPE", "FieldMetrics", "Measure", "relabel"]

disable_created_metrics()  # no `_created` series beside every counter

# Act latency is the service's promise (p95 <= 100 ms at fleet load): fine buckets below.
_LATENCY_BUCKETS = (
    0.005, 0.01, 0.02, 0.03, 0.05, 0.075, 0.1, 0.15, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0,
)  # fmt: skip


#: Gauges summed over the planning processes' :meth:`FieldSessions.stats` at each scrape:
#: (stat, metric name without the prefix, help).
_SESSION_GAUGES = (
    ("live", "live_sessions", "Sessions in workers' memory"),
    ("live_bytes", "live_session_bytes", "Bytes of the arrays sessions in workers' memory own"),
    ("template_bytes", "shared_agent_bytes", "Bytes of the agents sessions share until their first observe"),
    ("evicted", "evicted_sessions", "Sessions evicted from memory since the workers started"),
    ("over_budget", "over_budget_requests", "Requests after which the sessions in memory stayed over a budget, every one over it active"),
    ("rebuilt", "rebuilt_sessions", "Sessions rebuilt from their journals since the workers started"),
    ("rebuild_seconds", "rebuild_seconds", "Seconds spent replaying journals since the workers started"),
    ("archived", "archived_sessions", "Sessions ingested into the archive since the workers started"),
    ("expired", "expired_sessions", "Sessions closed by the service (idle) since the workers started"),
    ("rss_bytes", "worker_rss_bytes", "Resident memory of the planning processes"),
)  # fmt: skip


class FieldMetrics:
    """Counters and histograms of one service.

    Request metrics are labelled by the route's template (``/sessions/{session_id}/act``), never
    by a session id, so their number stays bounded. ``sessions``: also the gauges of the
    sessions and the processes that plan them (not for a front, whose workers report theirs).
    """

    def __init__(self, prefix: str = "clusterte_field", sessions: bool = True) -> None:
        self.registry = CollectorRegistry()
        r = self.registry
        self.requests = Counter(
            f"{prefix}_requests", "Requests answered", ["route", "status"], registry=r
        )
        self.latency = Histogram(
            f"{prefix}_request_seconds",
            "Seconds from request to answer",
            ["route"],
            buckets=_LATENCY_BUCKETS,
            registry=r,
        )
        self.errors = Counter(
            f"{prefix}_errors", "Requests refused or failed, by status", ["status"],
            registry=r,
        )  # fmt: skip
        self.plan = Histogram(
            f"{prefix}_plan_seconds",
            "Planning seconds of an act (MCTS)",
            buckets=_LATENCY_BUCKETS,
            registry=r,
        )
        self._sessions: dict[str, Gauge] = {}
        if sessions:
            self.open_sessions = Gauge(
                f"{prefix}_open_sessions", "Sessions journaled and not closed", registry=r
            )
            self.workers = Gauge(f"{prefix}_workers", "Processes planning", registry=r)
            self._sessions = {
                stat: Gauge(f"{prefix}_{name}", text, registry=r)
                for stat, name, text in _SESSION_GAUGES
            }

    def observe_request(self, route: str, status: int, seconds: float) -> None:
        self.requests.labels(route, str(status)).inc()
        self.latency.labels(route).observe(seconds)
        if status >= 400:
            self.errors.labels(str(status)).inc()

    def render(self, open_sessions: int = 0, workers: list[dict[str, Any]] = ()) -> bytes:
        """The text exposition, with the session gauges set from a fresh look at the workers."""
        if self._sessions:
            self.open_sessions.set(open_sessions)
            self.workers.set(len(workers))
            for stat, gauge in self._sessions.items():
                gauge.set(sum(w[stat] for w in workers))
        return generate_latest(self.registry)


def relabel(text: str, label: str, value: str, with_help: bool) -> list[str]:
    """Lines of a text exposition with ``label="value"`` added to every sample (the metrics of
    several workers in one answer); ``with_help``: keep the ``# HELP`` / ``# TYPE`` lines."""
    out = []
    for line in text.splitlines():
        if not line or line.startswith("#"):
            if with_help and line:
                out.append(line)
            continue
        name, sep, rest = line.partition("{")
        if sep:
            out.append(f'{name}{{{label}="{value}",{rest}')
        else:
            name, _, number = line.partition(" ")
            out.append(f'{name}{{{label}="{value}"}} {number}')
    return out


class Measure:
    """ASGI middleware: every answer's route template, status and seconds into the metrics."""

    def __init__(self, app, metrics: FieldMetrics) -> None:
        self.app, self.metrics = app, metrics

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        t0, status = time.perf_counter(), 500

        async def send_status(message):
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_status)
        finally:
            route = getattr(scope.get("route"), "path", "unmatched")
            self.metrics.observe_request(route, status, time.perf_counter() - t0)
