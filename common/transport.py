"""Zenoh sessions for the services: a router, and clients that find it at one endpoint.

Clients keep retrying while the router is away and reconnect by themselves when it comes
back; multicast scouting is off, so a cluster only ever talks through its router.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable

import zenoh


def client_config(router: str) -> zenoh.Config:
    """Client mode, connected to ``router`` (e.g. "tcp/127.0.0.1:7447"); opening gives up
    after 1 s (``open_client`` tries again), an open session reconnects by itself."""
    return zenoh.Config.from_json5(
        json.dumps(
            {
                "mode": "client",
                "connect": {
                    "endpoints": [router],
                    "timeout_ms": {"client": 1000},
                    "exit_on_failure": {"client": False},
                    "retry": {"period_init_ms": 200, "period_max_ms": 1000},
                },
                "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
            }
        )
    )


def router_config(listen: str) -> zenoh.Config:
    """Router mode listening on ``listen``."""
    return zenoh.Config.from_json5(
        json.dumps(
            {
                "mode": "router",
                "listen": {"endpoints": [listen]},
                "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
            }
        )
    )


def open_client(router: str, stop: Callable[[], bool] = lambda: False) -> zenoh.Session:
    """A client session, waiting (in 1 s attempts, so signal handlers run in between) until
    the router answers; raises ``ConnectionError`` once ``stop()`` turns true."""
    while True:
        try:
            return zenoh.open(client_config(router))
        except zenoh.ZError:
            if stop():
                raise ConnectionError(f"no Zenoh router at {router}") from None
            time.sleep(0.5)


# Rollout chunks wait for room in Zenoh's queues instead of being dropped when they are full
# (the learner's throughput is the cluster's); everything else uses Zenoh's default (drop),
# because a lost weights, outcome or level message is superseded by the next one.
RELIABLE = {"congestion_control": zenoh.CongestionControl.BLOCK}


def query(
    session: zenoh.Session, key: str, payload: bytes | None, timeout_s: float
) -> bytes | None:
    """Payload of the first OK reply to a query on ``key``, or None (no answer in time)."""
    replies = session.get(key, payload=payload, timeout=timeout_s)
    for reply in replies:
        if reply.ok is not None:
            return reply.ok.payload.to_bytes()
    return None


def wait_for(
    session: zenoh.Session, key: str, payload: bytes | None, timeout_s: float, retry_s: float = 0.5
) -> bytes | None:
    """``query`` repeated until an answer arrives or ``timeout_s`` passes."""
    end = time.monotonic() + timeout_s
    while True:
        got = query(session, key, payload, min(2.0, max(0.1, end - time.monotonic())))
        if got is not None or time.monotonic() >= end:
            return got
        time.sleep(retry_s)
