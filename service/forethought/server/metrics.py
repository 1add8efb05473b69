"""Prometheus metrics of one service instance (its own registry, so tests can make many).

::

    forethought_requests_total{transport, operation, code}      code: "ok" or a problem code
    forethought_request_duration_seconds{transport, operation}  histogram
    forethought_verdicts_total{scenario, verdict}               verdict: safe | unsafe
    forethought_states_total{scenario, source}                  source: graph | expanded | unknown
    forethought_graph_cache_total{layer, result}                memory|disk x hit|miss|corrupt
    forethought_build_jobs_total{status}                        running | succeeded | failed
    forethought_build_jobs_running
    forethought_scenarios{status}                               loading | ready | failed

The per-request ones cost a request one ``deque.append`` (thread-safe, no lock): the events are
folded into plain counts when the registry is scraped, or every ``FOLD_EVERY`` events. Updating
six locked prometheus children per request instead took a fifth of a trivial zenoh round trip.
"""

from __future__ import annotations

import threading
from bisect import bisect_left
from collections import defaultdict, deque
from collections.abc import Callable, Iterator
from typing import Any

from prometheus_client import CONTENT_TYPE_LATEST as CONTENT_TYPE
from prometheus_client import CollectorRegistry, Counter, Gauge, disable_created_metrics, generate_latest
from prometheus_client.core import CounterMetricFamily, HistogramMetricFamily, Metric
from prometheus_client.registry import Collector
from prometheus_client.utils import floatToGoString

__all__ = ["CONTENT_TYPE", "ServiceMetrics"]

BUCKETS = (
    50e-6, 100e-6, 200e-6, 400e-6, 800e-6, 1.6e-3, 3.2e-3, 6.4e-3, 12.8e-3, 25.6e-3, 51.2e-3,
    0.1, 0.2, 0.4, 0.8, 1.6, 3.2, 6.4,
)  # fmt: skip
"""Upper bounds of the latency histogram, in seconds (then +Inf)."""

FOLD_EVERY = 10_000
"""Pending events that make the next request fold them (bounds memory without a scraper)."""

_REQUEST, _COUNT, _CACHE = 0, 1, 2


class ServiceMetrics:
    """The service's metrics: hot per-request families folded from events, the rest prometheus."""

    def __init__(self) -> None:
        disable_created_metrics()  # the *_created series double the output for nothing we use
        self.registry = CollectorRegistry()
        r = self.registry
        self.build_jobs = Counter(
            "forethought_build_jobs", "Build jobs by status reached.", ["status"], registry=r
        )
        self.build_jobs_running = Gauge(
            "forethought_build_jobs_running", "Build jobs running now.", registry=r
        )
        self.scenarios = Gauge(
            "forethought_scenarios", "Registered scenarios by status.", ["status"], registry=r
        )
        self._events: deque[tuple[Any, ...]] = deque()
        self._fold_lock = threading.Lock()
        self._requests: defaultdict[tuple[str, str, str], int] = defaultdict(int)
        self._latency: dict[tuple[str, str], list[float]] = {}  # bucket counts, then the sum
        self._verdicts: defaultdict[tuple[str, str], int] = defaultdict(int)
        self._states: defaultdict[tuple[str, str], int] = defaultdict(int)
        self._cache: defaultdict[tuple[str, str], int] = defaultdict(int)
        r.register(_Folded(self))

    # -- the hot path: one append each ---------------------------------------------------------
    def observe(self, transport: str, operation: str, code: str, seconds: float) -> None:
        """One request answered (``code`` "ok") or refused (a problem code), and its latency."""
        self._push((_REQUEST, transport, operation, code, seconds))

    def observer(self, transport: str, operation: str) -> Callable[[float], None]:
        """A bound :meth:`observe` for the answered requests of one operation."""
        push = self._push

        def observe(seconds: float) -> None:
            push((_REQUEST, transport, operation, "ok", seconds))

        return observe

    def count(self, scenario: str, by_source: dict[str, int], n_safe: int, n_unsafe: int) -> None:
        """One answer's states (by where their verdicts came from) and action verdicts."""
        self._push((_COUNT, scenario, by_source, n_safe, n_unsafe))

    def cache_event(self, layer: str, result: str) -> None:
        self._push((_CACHE, layer, result))

    def _push(self, event: tuple[Any, ...]) -> None:
        events = self._events
        events.append(event)
        if len(events) >= FOLD_EVERY:
            self.fold()

    # -- cold --------------------------------------------------------------------------------------
    def job_event(self, status: str) -> None:
        self.build_jobs.labels(status).inc()
        if status == "running":
            self.build_jobs_running.inc()
        else:
            self.build_jobs_running.dec()

    def fold(self) -> None:
        """Move the pending events into the counts (called on scrape)."""
        with self._fold_lock:
            pop = self._events.popleft
            while True:
                try:
                    event = pop()
                except IndexError:
                    return
                kind = event[0]
                if kind == _REQUEST:
                    _, transport, operation, code, seconds = event
                    self._requests[transport, operation, code] += 1
                    counts = self._latency.get((transport, operation))
                    if counts is None:
                        counts = self._latency[transport, operation] = [0.0] * (len(BUCKETS) + 2)
                    counts[bisect_left(BUCKETS, seconds)] += 1
                    counts[-1] += seconds
                elif kind == _COUNT:
                    _, scenario, by_source, n_safe, n_unsafe = event
                    for source, states in by_source.items():
                        self._states[scenario, source] += states
                    self._verdicts[scenario, "safe"] += n_safe
                    self._verdicts[scenario, "unsafe"] += n_unsafe
                else:
                    _, layer, result = event
                    self._cache[layer, result] += 1

    def render(self) -> bytes:
        return generate_latest(self.registry)


class _Folded(Collector):
    """Exposes the folded counts as prometheus families."""

    def __init__(self, metrics: ServiceMetrics) -> None:
        self.metrics = metrics

    def collect(self) -> Iterator[Metric]:
        m = self.metrics
        m.fold()
        with m._fold_lock:
            requests = CounterMetricFamily(
                "forethought_requests", "Requests answered.", labels=["transport", "operation", "code"]
            )
            for request_labels, value in sorted(m._requests.items()):
                requests.add_metric(list(request_labels), value)
            latency = HistogramMetricFamily(
                "forethought_request_duration_seconds",
                "Time to answer a request, in the service.",
                labels=["transport", "operation"],
            )
            for latency_labels, counts in sorted(m._latency.items()):
                cumulative, buckets = 0.0, []
                for bound, count in zip((*BUCKETS, float("inf")), counts[:-1], strict=True):
                    cumulative += count
                    buckets.append((floatToGoString(bound), cumulative))
                latency.add_metric(list(latency_labels), buckets, counts[-1])
            verdicts = CounterMetricFamily(
                "forethought_verdicts", "Action verdicts given.", labels=["scenario", "verdict"]
            )
            for labels, value in sorted(m._verdicts.items()):
                verdicts.add_metric(list(labels), value)
            states = CounterMetricFamily(
                "forethought_states",
                "States judged, by where the verdicts came from.",
                labels=["scenario", "source"],
            )
            for labels, value in sorted(m._states.items()):
                states.add_metric(list(labels), value)
            cache = CounterMetricFamily(
                "forethought_graph_cache", "Graph cache lookups.", labels=["layer", "result"]
            )
            for labels, value in sorted(m._cache.items()):
                cache.add_metric(list(labels), value)
        yield from (requests, latency, verdicts, states, cache)
