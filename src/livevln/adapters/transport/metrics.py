"""The navigator server's Prometheus metrics (``GET /metrics``), with ``prometheus-client``
(the ``[metrics]`` extra, imported only here and only when a server starts).

Per server, its own registry (two servers in one process never share a count):

- ``livevln_request_seconds{phase}``: histogram of each answered infer request's server
  seconds, by phase: ``queue`` (from its frame's arrival to its inference's start: the queue
  time), ``inference`` (the model's pass, simulated model time included) and ``total``;
- ``livevln_batch_size``: histogram of the requests answered by each reply's pass;
- ``livevln_sessions``: gauge of the sessions open now; ``livevln_sessions_opened_total``;
- ``livevln_requests_total``: infer requests received;
- ``livevln_errors_total{code}``: errors sent to clients, by protocol error code;
- ``livevln_connections_shed_total``, ``livevln_accept_failures_total``: unauthenticated
  connections dropped to stay under the limits, accepts failed for want of descriptors.

The counters and the gauge are read from the server's own ``ServerStats`` at each scrape (one
count, kept in one place); the histograms are observed as each reply leaves.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping
from typing import Any

from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, Histogram, generate_latest
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric
from prometheus_client.registry import Collector

LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 0.75, 1.0, 1.5,
                   2.0, 3.0, 5.0, 10.0, 30.0)
"""Seconds: from a null navigator's microseconds to a slow VLM's seconds (NaVIDA's ~0.6 s)."""

PHASES = {"queue": "queue_s", "inference": "infer_s", "total": "server_s"}
"""Each phase's label and the reply's timing field it is read from."""


class _StatsCollector(Collector):
    """The server's counts, read from its ``ServerStats`` when scraped."""

    def __init__(self, stats: Callable[[], Any]) -> None:
        self._stats = stats

    def collect(self) -> Iterator[Metric]:
        stats = self._stats()
        yield GaugeMetricFamily("livevln_sessions", "Sessions open now",
                                value=stats.sessions_active)
        yield CounterMetricFamily("livevln_sessions_opened", "Sessions opened",
                                  value=stats.sessions_opened)
        yield CounterMetricFamily("livevln_requests", "Infer requests received",
                                  value=stats.requests)
        errors = CounterMetricFamily("livevln_errors", "Errors sent to clients, by code",
                                     labels=["code"])
        for code, n in sorted(stats.errors.items()):
            errors.add_metric([code], n)
        yield errors
        yield CounterMetricFamily("livevln_connections_shed",
                                  "Unauthenticated connections dropped to stay under the "
                                  "limits", value=stats.connections_shed)
        yield CounterMetricFamily("livevln_accept_failures",
                                  "Accepts failed for want of file descriptors",
                                  value=stats.accept_failures)


class ServerMetrics:
    """One server's registry: ``observe`` each reply's timing, ``exposition`` for a scrape."""

    content_type = CONTENT_TYPE_LATEST

    def __init__(self, stats: Callable[[], Any], navigator: str) -> None:
        self.registry = CollectorRegistry()
        self._latency = Histogram("livevln_request_seconds",
                                  f"Server seconds of each answered request ({navigator}), "
                                  "by phase: queue, inference, total",
                                  ["phase"], buckets=LATENCY_BUCKETS, registry=self.registry)
        self._batch = Histogram("livevln_batch_size", "Requests answered by each reply's pass",
                                buckets=(1, 2, 4, 8, 16, 32, 64), registry=self.registry)
        for phase in PHASES:  # every phase appears from the first scrape, at 0
            self._latency.labels(phase)
        self.registry.register(_StatsCollector(stats))

    def observe(self, timing: Mapping[str, float]) -> None:
        for phase, key in PHASES.items():
            self._latency.labels(phase).observe(max(0.0, float(timing[key])))
        self._batch.observe(float(timing.get("batch", 1.0)))

    def exposition(self) -> bytes:
        return bytes(generate_latest(self.registry))
