"""Prometheus metrics: one registry per app, no session-id labels (bounded cardinality)."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest

_MS_BUCKETS = (0.5, 1, 2, 5, 10, 20, 50, 100, 200, 500, 1000, 2000, 5000)
# Queue waits: fine around the default 2 s admission wait, so its deadline is visible.
_QUEUE_MS_BUCKETS = (1, 5, 10, 25, 50, 100, 250, 500, 1000, 1500, 2000, 2500, 3000, 5000, 10000)


class ServiceMetrics:
    def __init__(self):
        self.registry = CollectorRegistry()
        r = self.registry
        self.frames_received = Counter(
            "tracker_frames_received_total", "Frames received", ["transport"], registry=r
        )
        self.frames_processed = Counter(
            "tracker_frames_processed_total", "Frames tracked and committed", ["transport"], registry=r
        )
        self.frames_dropped = Counter(
            "tracker_frames_dropped_total", "Frames dropped before tracking", ["reason"], registry=r
        )
        self.errors = Counter("tracker_errors_total", "Errors by problem code", ["code"], registry=r)
        self.stage_ms = Histogram(
            "tracker_stage_latency_ms",
            "Per-frame latency by stage (ms)",
            ["stage"],
            buckets=_MS_BUCKETS,
            registry=r,
        )
        self._stage_children: dict[str, Histogram] = {}
        self.state_bytes = Histogram(
            "tracker_state_bytes",
            "Tracker state blob size",
            buckets=(1e4, 3e4, 1e5, 3e5, 1e6, 2e6, 5e6, 1e7),
            registry=r,
        )
        self.sessions_created = Counter("tracker_sessions_created_total", "Sessions created", registry=r)
        self.ws_connections = Gauge("tracker_ws_connections", "Open WebSocket streams", registry=r)
        self.inflight = Gauge("tracker_pool_inflight", "Frames in the worker pool", registry=r)
        self.pool_size = Gauge("tracker_pool_size", "Worker processes", registry=r)
        self.pool_restarts = Gauge("tracker_pool_restarts", "Worker processes replaced", registry=r)
        self.queue_wait_ms = Histogram(
            "tracker_queue_wait_ms",
            "Time spent waiting for a worker slot (ms), by outcome: admitted or timed_out (503)",
            ["outcome"],
            buckets=_QUEUE_MS_BUCKETS,
            registry=r,
        )
        self.admission_refused = Counter(
            "tracker_admission_refused_total",
            "Requests refused a worker slot (503 overloaded), by reason: busy (realtime frame, "
            "no slot free), queue_full, timed_out, closed",
            ["reason"],
            registry=r,
        )
        self.queued = Gauge("tracker_pool_queued", "Requests waiting for a worker slot", registry=r)
        self.drain_rate = Gauge(
            "tracker_pool_drain_rate", "Frames completed per second, last few seconds", registry=r
        )
        self.pool_affinity_hits = Gauge(
            "tracker_pool_affinity_hits",
            "Frames sent to the worker that already held their session's tracker (no state blob transfer)",
            registry=r,
        )
        self.pool_early_answers = Gauge(
            "tracker_pool_early_answers",
            "Frames answered once located, before the worker learned from them (checkpoint durability)",
            registry=r,
        )
        self.pool_queued_behind_learning = Gauge(
            "tracker_pool_queued_behind_learning",
            "Requests written to a worker while it was still learning from the frame before",
            registry=r,
        )

    def observe_admission(self, outcome: str, waited_s: float) -> None:
        """The worker pool's admission decisions (service.admission.Observer)."""
        if outcome in ("admitted", "timed_out"):
            self.queue_wait_ms.labels(outcome).observe(waited_s * 1000.0)
        if outcome != "admitted":
            self.admission_refused.labels(outcome).inc()

    def observe_result(self, result: dict, transport: str, state_bytes: int | None = None):
        self.frames_processed.labels(transport).inc()
        stages = self._stage_children
        for stage, ms in result.get("latency_ms", {}).items():
            child = stages.get(stage)
            if child is None:  # `labels()` locks and builds its key: once per stage, not per frame
                child = stages[stage] = self.stage_ms.labels(stage)
            child.observe(ms)
        if state_bytes:
            self.state_bytes.observe(state_bytes)

    def render(self) -> bytes:
        return generate_latest(self.registry)
