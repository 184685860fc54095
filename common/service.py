"""The skeleton every service shares: its Zenoh session and liveliness token, its metrics
registry and drop counter, guarded message handlers, signal handling and ``close``.

A service subclasses ``Service`` and writes ``start`` (open the session, declare what it
serves), ``serve`` (its main loop, until ``stopping`` is set) and, where it keeps state,
``on_close`` (save it). ``run_forever`` wires them: SIGTERM or SIGINT ends ``serve``, and
``close`` always runs, in this order: the liveliness token is withdrawn (peers see the
service go), every declared subscriber and queryable is withdrawn and the handlers still
running are waited for (at most ``DRAIN_S``; none starts after that), then ``on_close``,
then the session is closed. ``start`` declares the token with ``announce`` once the
subscribers and queryables it serves are declared.

Each start of a service has a random ``session_id``; its liveliness token names it
(``common/keys.py``), and a service that must be alone in its run (the learner, the
curriculum service) refuses to start while another one's token is live (``ensure_alone``).

A handler that raises never takes a service down: ``guard`` counts the message as dropped
(reason ``handler_error``) and logs its traceback at most once per interval and channel.
"""

from __future__ import annotations

import logging
import secrets
import signal
import threading
import time
from collections.abc import Callable, Iterable
from typing import Any

import zenoh
from prometheus_client import CollectorRegistry

from common.credentials import Credentials
from common.keys import Keys
from common.metrics import DropCounter, Metric, MetricSpec, register, serve_metrics
from common.transport import DEFAULT_MAX_MESSAGE_BYTES, open_client

ERROR_LOG_INTERVAL_S = 60.0  # a channel's handler traceback is logged at most this often
DRAIN_S = 5.0  # close waits at most this long for running handlers
ALONE_QUERY_S = 2.0  # how long ``ensure_alone`` listens for another instance's token
ALREADY_RUNNING = 3  # the exit status of a service refused beside a live one


class AlreadyRunningError(RuntimeError):
    """Another instance of a service that must be alone in its run is live."""


class Service:
    """Base of the actor, learner, curriculum and router services. ``name`` is the metric
    prefix and the liveliness kind (``cts/<run>/alive/<name>/...``). ``credentials``: the
    role's TLS identity (None: an insecure plain-TCP link, logged loudly)."""

    def __init__(
        self,
        name: str,
        run: str,
        router: str,
        drop_log_s: float = 60.0,
        credentials: Credentials | None = None,
        max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
    ) -> None:
        self.name, self.run, self.router = name, run, router
        self.credentials = credentials
        self.max_message_bytes = max_message_bytes
        self.session_id = secrets.token_hex(8)
        self.keys = Keys(run)
        self.log = logging.getLogger(name)
        self.registry = CollectorRegistry()
        self.drops = DropCounter(self.registry, name, run, drop_log_s)
        self.stopping = threading.Event()  # set: the main loop returns
        self.session: zenoh.Session | None = None
        self._token: Any = None
        self.announced = False  # the token was declared: the service ran (``on_close``)
        self.yielded = False  # it stopped for another live instance: it saves nothing
        self._declared: list[Any] = []
        self._error_logged: dict[str, float] = {}
        self._error_lock = threading.Lock()
        self._handlers = threading.Condition()  # guards the two below
        self._running = 0  # handlers running now
        self._closing = False  # no handler starts once set
        self._closed = False

    # ------------------------------------------------------------------ metrics
    def metrics(
        self, specs: Iterable[MetricSpec], buckets: dict[str, list[float]] | None = None
    ) -> dict[str, Metric]:
        """The metrics of a service's table in its registry, by name (``register``)."""
        return register(self.registry, specs, buckets)

    def serve_metrics(self, port: int) -> int:
        """Serve the registry on ``port`` (0: no endpoint)."""
        return serve_metrics(self.registry, port)

    # ------------------------------------------------------------------ transport
    def open_session(self) -> zenoh.Session:
        """Open the client session, waiting for the router while not stopping (raises
        ``ConnectionError`` once stopping)."""
        self.session = open_client(
            self.router, self.credentials, self.stopping.is_set, self.max_message_bytes
        )
        return self.session

    def announce(self, *parts: str) -> None:
        """Declare this instance's liveliness token, ``cts/<run>/alive/<name>/<parts>``."""
        assert self.session is not None
        self._token = self.session.liveliness().declare_token(self.keys.alive(self.name, *parts))
        self.announced = True

    def ensure_alone(self, pattern: str, what: str) -> None:
        """Raise ``AlreadyRunningError`` if a liveliness token matching ``pattern`` (whose
        last element is a session id) is live; ``what`` names the other instance. Then keep
        watching: of two instances that passed this check at once, or one that comes back
        after being cut off, the one with the larger session id stops (``yield_to``)."""
        assert self.session is not None
        replies = self.session.liveliness().get(pattern, timeout=ALONE_QUERY_S)
        live = [str(r.ok.key_expr) for r in replies if r.ok is not None]
        if live:
            raise AlreadyRunningError(
                f"{what} of run {self.run!r} is already running ({live[0]}): refusing to "
                "start a second one; stop it first, or use another run name"
            )

        def on_token(sample: zenoh.Sample) -> None:
            other = Keys.last_segment(str(sample.key_expr))
            if sample.kind == zenoh.SampleKind.PUT and other != self.session_id:
                self.yield_to(other, what)

        watch = self.session.liveliness().declare_subscriber(
            pattern, self.guard("liveliness", on_token), history=True
        )
        self.declare(watch)

    def yield_to(self, other: str, what: str) -> None:
        """Another instance with session id ``other`` is live: stop if ours is the larger
        (exit status ``ALREADY_RUNNING``, no state saved: ``yielded``)."""
        if other > self.session_id or self.yielded:
            return
        self.yielded = True
        self.log.error(
            "%s of run %r with session %s is live beside this one (%s): this one stops and "
            "saves nothing", what, self.run, other, self.session_id,
        )  # fmt: skip
        self.request_stop()

    def declare(self, *entities: Any) -> None:
        """Keep Zenoh subscribers, queryables and publishers to undeclare at ``close``."""
        self._declared.extend(entities)

    def guard(self, channel: str, fn: Callable[[Any], None]) -> Callable[[Any], None]:
        """``fn`` as a Zenoh callback that counts and logs any exception instead of raising."""

        def guarded(arg: Any) -> None:
            with self._handlers:
                if self._closing:
                    return
                self._running += 1
            try:
                fn(arg)
            except Exception as err:  # never let a message take the service down
                self.handler_failed(channel, err)
            finally:
                with self._handlers:
                    self._running -= 1
                    self._handlers.notify_all()

        return guarded

    def handler_failed(self, channel: str, err: Exception) -> None:
        """Count a failed handler as a dropped message and log its traceback (rate-limited)."""
        self.drops.drop(channel, "handler_error", repr(err)[:200])
        now = time.monotonic()
        with self._error_lock:
            due = now - self._error_logged.get(channel, -1e18) >= ERROR_LOG_INTERVAL_S
            if due:
                self._error_logged[channel] = now
        if due:
            self.log.error("error in the %s handler", channel, exc_info=err)

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        """Open the session and declare what the service serves."""
        raise NotImplementedError

    def serve(self) -> None:
        """The main loop; returns once ``stopping`` is set (or its work is done)."""
        self.stopping.wait()

    def on_close(self) -> None:
        """Save what must survive a restart; runs in ``close`` once no handler can run."""

    def request_stop(self) -> None:
        """Make ``serve`` return (thread-safe, and safe in a signal handler)."""
        self.stopping.set()

    def run_forever(self) -> int:
        """Start (unless started), serve until SIGTERM or SIGINT, then close (and put the
        signal handlers back). Returns the exit status: 0, or ``ALREADY_RUNNING`` (logged)
        when another instance holds this one's place (``AlreadyRunningError``)."""
        previous = {}
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGTERM, signal.SIGINT):
                previous[sig] = signal.signal(sig, self._on_signal)
        try:
            if self.session is None:
                self.start()
            self.serve()
            if self.yielded:
                return ALREADY_RUNNING
        except AlreadyRunningError as err:
            self.log.error("%s", err)
            return ALREADY_RUNNING
        except ConnectionError:
            if not self.stopping.is_set():
                raise
            self.log.info("stopped before the router answered")
        finally:
            self.close()
            for sig, handler in previous.items():
                signal.signal(sig, handler)
        return 0

    def _on_signal(self, signum: int, _frame: object) -> None:
        self.log.info("received %s, shutting down", signal.Signals(signum).name)
        self.request_stop()

    def close(self) -> None:
        """Withdraw the token and the handlers, wait for running handlers, ``on_close``, then
        close the session (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self.stopping.set()
        self._undeclare([self._token, *self._declared])
        self._token, self._declared = None, []
        with self._handlers:
            self._closing = True
            if not self._handlers.wait_for(lambda: self._running == 0, DRAIN_S):
                self.log.warning("%d handlers still running at close", self._running)
        try:
            self.on_close()
        finally:
            if self.session is not None:
                self.session.close()
                self.session = None

    def _undeclare(self, entities: list[Any]) -> None:
        for entity in entities:
            if entity is None:
                continue
            try:
                entity.undeclare()
            except Exception:  # the session is already gone
                self.log.debug("undeclare failed", exc_info=True)
