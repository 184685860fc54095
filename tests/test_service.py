"""The service skeleton: guarded handlers, close order, run_forever."""

from __future__ import annotations

import logging

import pytest

from common.service import Service


class Recorder:
    def __init__(self, name: str, log: list[str]) -> None:
        self.name, self.log = name, log

    def undeclare(self) -> None:
        self.log.append(f"undeclare {self.name}")


class Probe(Service):
    def __init__(self) -> None:
        super().__init__("probe", "run", "tcp/127.0.0.1:1")
        self.events: list[str] = []

    def start(self) -> None:
        self.declare(Recorder("sub", self.events), Recorder("queryable", self.events))
        self._token = Recorder("token", self.events)
        self.session = None  # no router: nothing to open

    def serve(self) -> None:
        self.events.append("serve")

    def on_close(self) -> None:
        self.events.append("on_close")


def test_a_failing_handler_is_counted_and_its_traceback_logged_once(caplog) -> None:
    svc = Probe()

    def bad(_: object) -> None:
        raise RuntimeError("boom")

    handler = svc.guard("rollout", bad)
    with caplog.at_level(logging.ERROR, logger="probe"):
        handler(None)
        handler(None)
    assert svc.drops.counts() == {("rollout", "handler_error"): 2}
    tracebacks = [r for r in caplog.records if r.exc_info]
    assert len(tracebacks) == 1 and "boom" in caplog.text


def test_close_withdraws_the_token_then_the_handlers_then_saves_once() -> None:
    svc = Probe()
    svc.run_forever()
    assert svc.events == [
        "serve", "undeclare token", "undeclare sub", "undeclare queryable", "on_close",
    ]  # fmt: skip
    svc.close()
    assert svc.events.count("on_close") == 1 and svc.stopping.is_set()


def test_close_waits_for_a_running_handler_and_no_handler_starts_after_it() -> None:
    import threading

    svc = Probe()
    svc.start()
    inside, release, calls = threading.Event(), threading.Event(), []

    def slow(arg: object) -> None:
        calls.append(arg)
        inside.set()
        release.wait(5.0)
        svc.events.append("handler done")

    handler = svc.guard("outcomes", slow)
    worker = threading.Thread(target=handler, args=("first",))
    worker.start()
    assert inside.wait(5.0)
    closer = threading.Thread(target=svc.close)
    closer.start()
    closer.join(0.3)
    assert closer.is_alive() and "on_close" not in svc.events  # waiting for the handler
    release.set()
    closer.join(5.0)
    worker.join(5.0)
    assert svc.events[-2:] == ["handler done", "on_close"]
    handler("late")
    assert calls == ["first"]


def test_a_stop_before_the_router_answers_is_a_clean_stop() -> None:
    class Waiting(Probe):
        def start(self) -> None:
            self.request_stop()  # SIGTERM while waiting for the router
            raise ConnectionError("no router")

    svc = Waiting()
    svc.run_forever()
    assert svc.events == ["on_close"]


def test_run_forever_closes_when_start_fails() -> None:
    class Broken(Probe):
        def start(self) -> None:
            super().start()
            raise ConnectionError("no router")

    svc = Broken()
    with pytest.raises(ConnectionError):
        svc.run_forever()
    assert "on_close" in svc.events and "serve" not in svc.events


def test_run_forever_puts_the_signal_handlers_back() -> None:
    import signal

    before = signal.getsignal(signal.SIGTERM)
    Probe().run_forever()
    assert signal.getsignal(signal.SIGTERM) is before


def test_of_two_live_instances_the_one_with_the_larger_session_id_stops(caplog) -> None:
    from common.service import ALREADY_RUNNING

    a, b = Probe(), Probe()
    a.session_id, b.session_id = "1" * 16, "2" * 16
    a.yield_to(b.session_id, "a probe")
    b.yield_to(a.session_id, "a probe")
    assert (a.yielded, a.stopping.is_set()) == (False, False)
    assert (b.yielded, b.stopping.is_set()) == (True, True)
    assert "this one stops and saves nothing" in caplog.text
    assert b.run_forever() == ALREADY_RUNNING  # serve ran, then the yield decides the status
    assert a.run_forever() == 0
