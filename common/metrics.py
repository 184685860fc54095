"""Prometheus metrics shared by the services: how a service declares its metrics (one
``MetricSpec`` per metric, in one table per service), the endpoint, and the drop counter
for bad messages.

Every metric is labelled by ``run`` first, then by the spec's labels. The dashboard
(``services/cluster/dashboard.py``) and the console page are checked against the tables.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, start_http_server
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily

log = logging.getLogger(__name__)

GAUGE, COUNTER, HISTOGRAM = "gauge", "counter", "histogram"
_SUFFIXES = {GAUGE: ("",), COUNTER: ("_total",), HISTOGRAM: ("_bucket", "_sum", "_count")}


@dataclass(frozen=True)
class MetricSpec:
    """One metric: its name (a counter's without ``_total``), kind, help text and the label
    names after ``run``."""

    name: str
    kind: str
    doc: str
    labels: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if self.kind not in _SUFFIXES:
            raise ValueError(
                f"metric {self.name}: kind {self.kind!r}, not one of {list(_SUFFIXES)}"
            )

    @property
    def series(self) -> tuple[str, ...]:
        """The names its samples carry in Prometheus (``_total``, ``_bucket``, ...)."""
        return tuple(self.name + s for s in _SUFFIXES[self.kind])


Metric = Gauge | Counter | Histogram


def register(
    registry: CollectorRegistry,
    specs: Iterable[MetricSpec],
    buckets: dict[str, list[float]] | None = None,
) -> dict[str, Metric]:
    """One Prometheus metric per spec in ``registry``, by name; a histogram takes its
    buckets from ``buckets``."""
    out: dict[str, Metric] = {}
    for spec in specs:
        labels = ["run", *spec.labels]
        if spec.kind == HISTOGRAM:
            edges = (buckets or {})[spec.name]
            out[spec.name] = Histogram(
                spec.name, spec.doc, labels, buckets=edges, registry=registry
            )
        else:
            kind = Gauge if spec.kind == GAUGE else Counter
            out[spec.name] = kind(spec.name, spec.doc, labels, registry=registry)
    return out


def family(spec: MetricSpec) -> GaugeMetricFamily | CounterMetricFamily:
    """An empty metric family of ``spec``, for a collector that reads its values at scrape
    time."""
    kind = {GAUGE: GaugeMetricFamily, COUNTER: CounterMetricFamily}[spec.kind]
    return kind(spec.name, spec.doc, labels=["run", *spec.labels])


def drop_metric(service: str) -> MetricSpec:
    """The drop counter of ``service`` (``DropCounter``)."""
    return MetricSpec(
        f"{service}_messages_dropped",
        COUNTER,
        "Messages dropped, by channel and reason",
        ("channel", "reason"),
    )


def metrics_address() -> str:
    """The address metrics endpoints bind: ``CTS_METRICS_ADDR``, default 127.0.0.1 (set
    0.0.0.0 where a Prometheus on another host or container scrapes them)."""
    return os.environ.get("CTS_METRICS_ADDR", "127.0.0.1")


def serve_metrics(registry: CollectorRegistry, port: int) -> int:
    """Serve ``registry`` on http://<metrics_address()>:port/metrics (port 0: no endpoint);
    returns the port."""
    if port:
        start_http_server(port, addr=metrics_address(), registry=registry)
    return port


class DropCounter:
    """Counts dropped messages by channel and reason (``<service>_messages_dropped_total``)
    and logs each (channel, reason) at most once per ``log_interval_s``."""

    def __init__(
        self, registry: CollectorRegistry, service: str, run: str, log_interval_s: float = 60.0
    ) -> None:
        spec = drop_metric(service)
        self._counter = register(registry, [spec])[spec.name]
        self.run = run
        self.interval = log_interval_s
        self._last: dict[tuple[str, str], float] = {}
        self._counts: dict[tuple[str, str], int] = {}
        self._lock = threading.Lock()  # drops come from several Zenoh threads

    def drop(self, channel: str, reason: str, detail: str = "") -> None:
        self._counter.labels(self.run, channel, reason).inc()
        key = (channel, reason)
        now = time.monotonic()
        with self._lock:
            self._counts[key] = self._counts.get(key, 0) + 1
            due = now - self._last.get(key, -1e18) >= self.interval
            if due:
                self._last[key] = now
        if due:
            log.warning("dropped a %s message (%s): %s", channel, reason, detail)

    def counts(self) -> dict[tuple[str, str], int]:
        """Drops so far by (channel, reason), a copy."""
        with self._lock:
            return dict(self._counts)
