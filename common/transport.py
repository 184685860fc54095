"""Zenoh sessions for the services: a router, and clients that find it at one endpoint.

Every link is TLS with client certificates (``common/credentials.py``), unless a service
was started with ``--insecure`` (plain TCP, logged loudly). Clients keep retrying while
the router is away and reconnect by themselves when it comes back; multicast scouting is
off, so a cluster only ever talks through its router.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable

import zenoh

from common.credentials import Credentials

log = logging.getLogger("transport")


INSECURE_WARNING = (
    "INSECURE: no TLS and no authentication on the Zenoh link; anyone who can reach the "
    "router can read this run and take it over (started with --insecure)"
)
DEFAULT_MAX_MESSAGE_BYTES = 64 * 2**20  # ``cluster.max_message_bytes``' default
CONNECT_WARN_S = 10.0  # while no router answers, ``open_client`` says so this often
# A link that is accepted but opens no session (a client that completes TLS and then says
# nothing) holds one of the router's ``ACCEPT_PENDING`` places for ``ACCEPT_TIMEOUT_MS``;
# while they are all held, a new client is turned away. With 200 such links a real client
# waited up to 12.8 s with Zenoh's defaults (100 places, 10 s), 5.3 s with these
# (``benchmarks/bench_half_open.py``). What is left is Zenoh's own: its TLS listener pauses
# 0.1 s after each failed handshake (a link that never starts TLS, garbage), whatever the
# settings, so 200 such links delay a new client by about 20 s (README, "Actor identities").
ACCEPT_TIMEOUT_MS = 3000
ACCEPT_PENDING = 1024
MAX_SESSIONS = 4096 + 64  # clients at once: the most actors of a run, and its services


def _common(max_message_bytes: int) -> dict:
    """Settings of every session: no scouting (a cluster only talks through its router), and
    Zenoh's own message size limit, so that a larger message is refused before it is
    reassembled (Zenoh's default is 1 GiB)."""
    return {
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"link": {"rx": {"max_message_size": max_message_bytes}}},
    }


def _tls(creds: Credentials, side: str) -> dict:
    """Zenoh's TLS settings for ``side`` ("listen" or "connect"), client certificates on."""
    return {
        "root_ca_certificate": str(creds.ca),
        f"{side}_private_key": str(creds.key),
        f"{side}_certificate": str(creds.cert),
        "enable_mtls": True,
    }


def check_endpoint(endpoint: str, creds: Credentials | None) -> None:
    """A ``tls/`` endpoint with credentials, a ``tcp/`` one without; raises ``ValueError``
    naming the mismatch."""
    scheme = endpoint.split("/", 1)[0]
    if creds is not None and scheme != "tls":
        raise ValueError(f"endpoint {endpoint!r}: with credentials use tls/HOST:PORT")
    if creds is None and scheme != "tcp":
        raise ValueError(f"endpoint {endpoint!r}: without credentials (--insecure) use tcp/...")


def client_config(
    router: str,
    creds: Credentials | None,
    max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
) -> zenoh.Config:
    """Client mode, connected to ``router`` ("tls/host:7447" with ``creds``, "tcp/..."
    without); opening gives up after 1 s (``open_client`` tries again), an open session
    reconnects by itself."""
    check_endpoint(router, creds)
    cfg = _common(max_message_bytes)
    cfg["mode"] = "client"
    cfg["connect"] = {
        "endpoints": [router],
        "timeout_ms": {"client": 1000},
        "exit_on_failure": {"client": False},
        "retry": {"period_init_ms": 200, "period_max_ms": 1000},
    }
    if creds is not None:
        cfg["transport"]["link"]["tls"] = _tls(creds, "connect")
    return zenoh.Config.from_json5(json.dumps(cfg))


def router_config(
    listen: str,
    creds: Credentials | None,
    access_control: dict | None = None,
    max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
) -> zenoh.Config:
    """Router mode listening on ``listen``; with ``creds`` TLS that accepts only clients
    with a certificate of the same CA, and ``access_control`` (Zenoh's ACL section)."""
    check_endpoint(listen, creds)
    cfg = _common(max_message_bytes)
    cfg["mode"] = "router"
    cfg["listen"] = {"endpoints": [listen]}
    cfg["transport"]["unicast"] = {
        "accept_timeout": ACCEPT_TIMEOUT_MS,
        "accept_pending": ACCEPT_PENDING,
        "max_sessions": MAX_SESSIONS,
    }
    if creds is not None:
        cfg["transport"]["link"]["tls"] = _tls(creds, "listen")
    if access_control is not None:
        cfg["access_control"] = access_control
    return zenoh.Config.from_json5(json.dumps(cfg))


def open_client(
    router: str,
    creds: Credentials | None,
    stop: Callable[[], bool] = lambda: False,
    max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
) -> zenoh.Session:
    """A client session, waiting (in 1 s attempts, so signal handlers run in between) until
    the router answers; raises ``ConnectionError`` once ``stop()`` turns true. A router that
    refuses the credentials looks the same as no router: its log says which."""
    config = client_config(router, creds, max_message_bytes)
    if creds is None:
        log.warning(INSECURE_WARNING)
    since = last_said = time.monotonic()
    while True:
        try:
            return zenoh.open(config)
        except zenoh.ZError:
            if stop():
                raise ConnectionError(f"no Zenoh router at {router}") from None
            if time.monotonic() - last_said >= CONNECT_WARN_S:
                last_said = time.monotonic()
                log.warning(
                    "no Zenoh router answers at %s for %.0f s: is it up, and %s", router,
                    last_said - since,
                    "does it take these credentials (the same CA, a certificate not expired, "
                    "the router's certificate made for this host name; see the router's log)"
                    if creds is not None else "does it run --insecure too?",
                )  # fmt: skip
            time.sleep(0.5)


# Rollout chunks wait for room in Zenoh's queues instead of being dropped when they are full
# (the learner's throughput is the cluster's); everything else uses Zenoh's default (drop),
# because a lost weights, outcome or level message is superseded by the next one.
RELIABLE = {"congestion_control": zenoh.CongestionControl.BLOCK}


def query(
    session: zenoh.Session, key: str, payload: bytes | None, timeout_s: float
) -> bytes | None:
    """Payload of the first OK reply to a query on ``key``, or None (no answer in time)."""
    return query_reply(session, key, payload, timeout_s)[0]


def query_reply(
    session: zenoh.Session, key: str, payload: bytes | None, timeout_s: float
) -> tuple[bytes | None, bytes | None]:
    """(payload of the first OK reply, payload of the first error reply) to a query on
    ``key``; (None, None) when nobody answered in time."""
    err = None
    for reply in session.get(key, payload=payload, timeout=timeout_s):
        if reply.ok is not None:
            return reply.ok.payload.to_bytes(), None
        if err is None and reply.err is not None:
            err = reply.err.payload.to_bytes()
    return None, err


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
