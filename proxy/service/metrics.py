"""Prometheus metrics of one proxy instance (its own CollectorRegistry).

The metrics are an EventBus subscriber: a daemon thread drains its queue, and a scrape drains it
first too, so ``GET /metrics`` reflects every event published before the scrape. Event-queue drops
of every subscriber (audit, metrics, dashboard) are read from the bus at scrape time.
Authentication failures and malformed frames are counted directly by the service (they are not
session events).
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily
from prometheus_client.registry import Collector

from safecontract.proxy.service.events import Event, EventBus

CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"

# Loopback round trips are ~0.3 ms; the watchdog default is 5 s: cover both ends.
_LATENCY_BUCKETS = (
    0.0001, 0.00025, 0.0005, 0.00075, 0.001, 0.002, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0,
)
_OVERHEAD_BUCKETS = (0.00005, 0.0001, 0.0002, 0.0003, 0.0005, 0.00075, 0.001, 0.002, 0.005, 0.01, 0.05, 0.1)


class _BusCollector(Collector):
    """Reads queue depth and drops of every subscriber at scrape time."""

    def __init__(self, bus: EventBus) -> None:
        self._bus = bus

    def collect(self) -> Iterator[CounterMetricFamily | GaugeMetricFamily]:
        drops = CounterMetricFamily(
            "safecontract_event_drops", "Events dropped from a full subscriber queue (oldest first)",
            labels=["subscriber"],
        )
        depth = GaugeMetricFamily("safecontract_event_queue_depth", "Events waiting in a subscriber queue",
                                  labels=["subscriber"])
        published = CounterMetricFamily("safecontract_events_published", "Events published on the bus")
        for name, st in self._bus.stats().items():
            drops.add_metric([name], st["dropped"])
            depth.add_metric([name], st["queued"])
        published.add_metric([], self._bus.published)
        yield drops
        yield depth
        yield published


class ProxyMetrics:
    """All metrics of one service instance."""

    def __init__(self, bus: EventBus, *, queue_size: int = 65_536) -> None:
        self.registry = CollectorRegistry(auto_describe=True)
        r = self.registry
        self.chunks = Counter("safecontract_chunks", "Chunks answered to robots (holds included)", ["mode"], registry=r)
        self.violations = Counter("safecontract_violations", "Contract violations in raw chunks", ["kind"], registry=r)
        self.holds = Counter("safecontract_holds", "Hold chunks sent", ["source"], registry=r)
        self.alarms = Counter("safecontract_alarms", "Alarms raised", ["source"], registry=r)
        self.faults = Counter("safecontract_faults", "Upstream faults (watchdog trips)", ["kind"], registry=r)
        self.sessions = Counter("safecontract_sessions", "Robot sessions opened", registry=r)
        # Read from the session registry at scrape time (exact even if an event was dropped).
        self.active_sessions = Gauge("safecontract_active_sessions", "Robot sessions currently connected", registry=r)
        self.outcomes = Counter("safecontract_outcomes", "Episode outcomes reported", ["success"], registry=r)
        self.resets = Counter("safecontract_resets", "Session resets", registry=r)
        self.upstream_latency = Histogram(
            "safecontract_upstream_latency_seconds", "Upstream round trip per chunk", buckets=_LATENCY_BUCKETS,
            registry=r,
        )
        self.guard_latency = Histogram(
            "safecontract_guard_seconds", "SafetyGuard.step time per chunk", buckets=_OVERHEAD_BUCKETS, registry=r
        )
        self.proxy_overhead = Histogram(
            "safecontract_proxy_overhead_seconds",
            "Time in the proxy per chunk, excluding the upstream round trip (decode, guard, encode)",
            buckets=_OVERHEAD_BUCKETS,
            registry=r,
        )
        # Sample dispersion (samples.py), from the chunk events' "samples" cost
        self.sample_inferences = Counter(
            "safecontract_sample_extra_inferences", "Extra samples requested upstream (sample dispersion)", registry=r)
        self.samples_missing = Counter(
            "safecontract_samples_missing", "Extra samples a chunk went without", ["reason"], registry=r)
        self.sample_wait = Histogram(
            "safecontract_sample_wait_seconds", "Time the robot's answer waited for the extra samples",
            buckets=_OVERHEAD_BUCKETS, registry=r,
        )
        # Counted directly by the service, not via events.
        self.auth_failures = Counter("safecontract_auth_failures", "Rejected tokens", ["surface", "reason"], registry=r)
        self.malformed_frames = Counter(
            "safecontract_malformed_frames", "Frames that failed validation", ["side"], registry=r
        )
        self.rejected_connections = Counter(
            "safecontract_rejected_connections", "Robot WebSocket upgrades refused", ["reason"], registry=r
        )
        r.register(_BusCollector(bus))

        self._sub = bus.subscribe("metrics", maxsize=queue_size)
        self._lock = threading.Lock()  # one drainer at a time (thread or scrape)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="safecontract-metrics", daemon=True)

    def track_active_sessions(self, count: Callable[[], int]) -> None:
        """Let the active-sessions gauge call ``count()`` at each scrape."""
        self.active_sessions.set_function(count)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._sub.close()
        if self._thread.is_alive():
            self._thread.join(2.0)

    def _run(self) -> None:
        # Poll every 100 ms instead of waking per event: a session publishes one event per chunk,
        # and a thread woken for each would compete with the event loop for the GIL.
        while not self._stop.wait(0.1):
            self.drain()

    def drain(self) -> None:
        """Apply every queued event now (called before a scrape)."""
        with self._lock:
            while True:
                batch = self._sub.get_batch(4096, timeout=0)
                if not batch:
                    return
                for ev in batch:
                    self._apply(ev)

    def _apply(self, ev: Event) -> None:
        p = ev.payload
        k = ev.kind
        if k == "chunk":
            self.chunks.labels(mode=str(p.get("mode", "unknown"))).inc()
            t = p.get("proxy_timing") or {}
            if p.get("raw") is not None and "upstream_ms" in t:
                self.upstream_latency.observe(t["upstream_ms"] / 1000.0)
                self.proxy_overhead.observe(max(0.0, t["total_ms"] - t["upstream_ms"]) / 1000.0)
                self.guard_latency.observe(t["guard_ms"] / 1000.0)
            cost = p.get("samples")
            if cost:
                self.sample_inferences.inc(cost.get("extra_inferences", 0))
                for reason in ("busy", "late", "failed"):
                    if cost.get(reason):
                        self.samples_missing.labels(reason=reason).inc(cost[reason])
                self.sample_wait.observe(cost.get("extra_wait_ms", 0.0) / 1000.0)
        elif k == "violation":
            for kind, n in (p.get("counts") or {}).items():
                self.violations.labels(kind=kind).inc(n)
        elif k == "hold":
            self.holds.labels(source=str(p.get("source", "guard"))).inc()
        elif k == "alarm":
            self.alarms.labels(source=str(p.get("source", "detector"))).inc()
        elif k == "fault":
            self.faults.labels(kind=str(p.get("kind", "unknown"))).inc()
        elif k == "session_start":
            self.sessions.inc()
        elif k == "outcome":
            self.outcomes.labels(success=str(bool(p.get("success"))).lower()).inc()
        elif k == "reset":
            self.resets.inc()

    def render(self) -> bytes:
        """Prometheus text exposition after draining pending events."""
        self.drain()
        return generate_latest(self.registry)
