"""The field service's ``/metrics`` (Prometheus text format, one registry per app)."""

from __future__ import annotations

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

__all__ = ["CONTENT_TYPE", "FieldMetrics"]

disable_created_metrics()  # no `_created` series beside every counter

# Act latency is the service's promise (p95 <= 100 ms at fleet load): fine buckets below.
_LATENCY_BUCKETS = (
    0.005, 0.01, 0.02, 0.03, 0.05, 0.075, 0.1, 0.15, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0,
)  # fmt: skip


class FieldMetrics:
    """Counters and histograms of one service.

    Request metrics are labelled by the route's template (``/sessions/{session_id}/act``), never
    by a session id, so their number stays bounded.
    """

    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        r = self.registry
        self.requests = Counter(
            "clusterte_field_requests", "Requests answered", ["route", "status"], registry=r
        )
        self.latency = Histogram(
            "clusterte_field_request_seconds",
            "Seconds from request to answer",
            ["route"],
            buckets=_LATENCY_BUCKETS,
            registry=r,
        )
        self.errors = Counter(
            "clusterte_field_errors", "Requests refused or failed, by status", ["status"],
            registry=r,
        )  # fmt: skip
        self.plan = Histogram(
            "clusterte_field_plan_seconds",
            "Planning seconds of an act (MCTS)",
            buckets=_LATENCY_BUCKETS,
            registry=r,
        )
        self.archived = Gauge(
            "clusterte_field_archived_sessions",
            "Sessions ingested into the archive since the workers started",
            registry=r,
        )
        self.expired = Gauge(
            "clusterte_field_expired_sessions",
            "Sessions closed by the service (idle) since the workers started",
            registry=r,
        )
        self.open_sessions = Gauge(
            "clusterte_field_open_sessions", "Sessions journaled and not closed", registry=r
        )
        self.live_sessions = Gauge(
            "clusterte_field_live_sessions", "Sessions in workers' memory", registry=r
        )
        self.evicted = Gauge(
            "clusterte_field_evicted_sessions",
            "Sessions evicted from memory since the workers started",
            registry=r,
        )
        self.rebuilt = Gauge(
            "clusterte_field_rebuilt_sessions",
            "Sessions rebuilt from their journals since the workers started",
            registry=r,
        )
        self.rebuild_seconds = Gauge(
            "clusterte_field_rebuild_seconds",
            "Seconds spent replaying journals since the workers started",
            registry=r,
        )
        self.workers = Gauge("clusterte_field_workers", "Processes planning", registry=r)
        self.rss = Gauge(
            "clusterte_field_worker_rss_bytes", "Resident memory of the planning processes",
            registry=r,
        )  # fmt: skip

    def observe_request(self, route: str, status: int, seconds: float) -> None:
        self.requests.labels(route, str(status)).inc()
        self.latency.labels(route).observe(seconds)
        if status >= 400:
            self.errors.labels(str(status)).inc()

    def render(self, open_sessions: int, workers: list[dict[str, Any]]) -> bytes:
        """The text exposition, with the gauges set from a fresh look at the workers."""
        self.open_sessions.set(open_sessions)
        self.live_sessions.set(sum(w["live"] for w in workers))
        self.evicted.set(sum(w["evicted"] for w in workers))
        self.rebuilt.set(sum(w["rebuilt"] for w in workers))
        self.rebuild_seconds.set(sum(w["rebuild_seconds"] for w in workers))
        self.archived.set(sum(w["archived"] for w in workers))
        self.expired.set(sum(w["expired"] for w in workers))
        self.workers.set(len(workers))
        self.rss.set(sum(w["rss_bytes"] for w in workers))
        return generate_latest(self.registry)
