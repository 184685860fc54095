"""Prometheus metrics shared by the services, and the drop counter for bad messages."""

from __future__ import annotations

import logging
import os
import threading
import time

from prometheus_client import CollectorRegistry, Counter, start_http_server

log = logging.getLogger(__name__)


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
        self._counter = Counter(
            f"{service}_messages_dropped",
            "Messages dropped, by channel and reason",
            ["run", "channel", "reason"],
            registry=registry,
        )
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
