"""The curriculum service as a real process over real Zenoh on loopback: leases, outcomes
and the levels they record, liveliness, restart with persisted state, and bad messages.

The link is plain TCP (``--insecure``): what is tested here is the service's own logic;
``test_security.py`` runs it on mutual TLS with access control."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import msgpack
import pytest
import zenoh
from waiting import wait_until

from common.channels import (
    ASSIGN_REQUEST,
    ASSIGNMENTS,
    CURRICULUM_STATE,
    CURRICULUM_SUMMARY,
    OUTCOMES,
)
from common.keys import Keys
from common.messages import (
    Assignments,
    AssignRequest,
    CurriculumStateMsg,
    CurriculumSummary,
    Outcome,
    Outcomes,
    SlotAssignment,
)
from common.transport import open_client, query, router_config, wait_for
from common.wire import SCHEMA_VERSION, decode, encode

REPO = Path(__file__).resolve().parents[1]
RUN = "curriculum-test"
MAX_BYTES = 4096


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Service:
    """``python -m services.curriculum`` as a child process."""

    def __init__(self, tmp: Path, router: str, grace_s: float = 2.0) -> None:
        self.config = tmp / "run.yaml"
        self.config.write_text(
            f"name: {RUN}\ncluster:\n  max_message_bytes: {MAX_BYTES}\n  drop_log_s: 1.0\n"
        )
        self.run_dir = tmp / "run"
        self.router = router
        self.grace_s = grace_s
        self.log = tmp / "service.log"
        self.proc: subprocess.Popen | None = None
        self.metrics_port = 0

    def start(self) -> None:
        self.metrics_port = _free_port()
        env = {k: v for k, v in os.environ.items() if not k.startswith("CTS_")}
        env["PYTHONUNBUFFERED"] = "1"
        cmd = [
            sys.executable, "-m", "services.curriculum", "--config", str(self.config),
            "--run-dir", str(self.run_dir), "--router", self.router,
            "--metrics-port", str(self.metrics_port), "--lease-grace-s", str(self.grace_s),
            "--insecure",
        ]  # fmt: skip
        with self.log.open("a") as log:
            self.proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=log, stderr=log)

    def stop(self, timeout: float = 10.0) -> int:
        assert self.proc is not None
        self.proc.send_signal(signal.SIGTERM)
        rc = self.proc.wait(timeout=timeout)
        self.proc = None
        return rc

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=5)
        self.proc = None

    def metrics(self) -> str:
        url = f"http://127.0.0.1:{self.metrics_port}/metrics"
        with urllib.request.urlopen(url, timeout=2) as r:
            return r.read().decode()


def session_of(actor: str) -> str:
    """A fixed session id per actor name."""
    return f"{zlib.crc32(actor.encode()):016x}"


@dataclass
class Cluster:
    client: zenoh.Session
    keys: Keys
    service: Service
    tokens: dict[str, zenoh.LivelinessToken] = field(default_factory=dict)
    episodes: dict[str, int] = field(default_factory=dict)

    def hold_token(self, actor: str) -> None:
        """Declare ``actor``'s liveliness token (its session: ``session_of``)."""
        if actor not in self.tokens:
            key = self.keys.alive("actor", actor, session_of(actor))
            self.tokens[actor] = self.client.liveliness().declare_token(key)

    def drop_token(self, actor: str) -> None:
        self.tokens.pop(actor).undeclare()

    def outcomes(self, actor: str, outs: list[Outcome]) -> bytes:
        """An outcomes message of ``actor``'s session, the outcomes numbered on from the last."""
        first = self.episodes.get(actor, 0)
        outs = [o.model_copy(update={"episode": first + i}) for i, o in enumerate(outs)]
        self.episodes[actor] = first + len(outs)
        return encode(OUTCOMES, Outcomes(actor=actor, session=session_of(actor), outcomes=outs))

    def state(self) -> CurriculumStateMsg:
        raw = query(self.client, self.keys.curriculum_state, None, 3.0)
        assert raw is not None, "no answer from the state queryable"
        return decode(raw, CURRICULUM_STATE, 1 << 26)[0]

    def state_when(
        self, pred: Callable[[CurriculumStateMsg], object], what: str, timeout: float = 5.0
    ) -> CurriculumStateMsg:
        """The first state (polled) for which ``pred`` holds."""
        found: list[CurriculumStateMsg] = []

        def check() -> bool:
            st = self.state()
            if pred(st):
                found.append(st)
                return True
            return False

        wait_until(check, timeout, what)
        return found[0]

    def wait_ready(self) -> None:
        got = wait_for(self.client, self.keys.curriculum_state, None, 15.0, retry_s=0.1)
        assert got is not None, "curriculum service did not come up: " + self.service_log()

    def assign(self, actor: str, n: int) -> Assignments:
        """Lease ``n`` slots for ``actor``, holding its token (asked again until the service
        has seen the token)."""
        self.hold_token(actor)
        req = AssignRequest(actor=actor, session=session_of(actor), num_slots=n)
        got = wait_until(
            lambda: query(self.client, self.keys.assign, encode(ASSIGN_REQUEST, req), 1.0),
            5.0,
            f"an answer to {actor}'s assign request",
        )
        return decode(got, ASSIGNMENTS, 1 << 26)[0]

    def service_log(self) -> str:
        log = self.service.log
        return log.read_text()[-3000:] if log.exists() else ""


@pytest.fixture
def cluster(tmp_path: Path) -> Iterator[Cluster]:
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    router = zenoh.open(router_config(endpoint, None))
    client = None
    service = Service(tmp_path, endpoint)
    try:
        client = open_client(endpoint, None)
        service.start()
        c = Cluster(client, Keys(RUN), service)
        c.wait_ready()
        yield c
    finally:
        service.kill()
        if client is not None:
            client.close()  # the tokens go with it
        router.close()


def _levels(slots: list[SlotAssignment]) -> dict[int, int]:
    return {s.slot: s.level for s in slots}


def test_leases_outcomes_liveliness_and_restart(cluster: Cluster) -> None:
    c, keys = cluster, cluster.keys
    got = c.assign("a1", 8)
    assert got.actor == "a1" and [s.slot for s in got.slots] == list(range(8))
    assert all(s.level == 0 for s in got.slots)
    assert c.assign("a1", 8) == got  # a repeated request: the same slots

    # the actor draws each next level; the service records it
    known = {s.slot: s.level for s in got.slots}
    for rnd in range(3):
        outs = []
        for s in got.slots:
            fail = rnd == 2 and s.slot % 2 == 1
            nxt = max(known[s.slot] - 1, 0) if fail else known[s.slot] + 1
            outs.append(Outcome(**{**s.model_dump(), "level": known[s.slot]}, episode=0,
                                success=not fail, failure=fail, length=50,
                                next_level=nxt))  # fmt: skip
            known[s.slot] = nxt
        c.client.put(keys.outcome("a1"), c.outcomes("a1", outs))
        c.state_when(
            lambda st, n=8 * (rnd + 1): sum(v.episodes for v in st.counters.values()) == n,
            f"round {rnd}'s outcomes",
        )
    st = c.state()
    assert (
        {s.slot: s.level for s in st.slots}
        == known
        == {i: 3 if i % 2 == 0 else 1 for i in range(8)}
    )
    assert st.ignored == {}
    levels = known
    assert _levels(c.assign("a1", 8).slots) == levels
    text = c.service.metrics()
    assert _metric(text, "curriculum_level_resyncs_total", run=RUN) == 0.0

    # a1's liveliness token goes away -> its slots go back to the pool, levels kept
    c.drop_token("a1")
    st = c.state_when(lambda s: all(x.actor is None for x in s.slots), "a1's release")
    assert {s.slot: s.level for s in st.slots} == levels
    assert st.unconfirmed == []

    # a2 gets those very slots, with their levels
    a2 = c.assign("a2", 8)
    assert _levels(a2.slots) == levels
    a3 = c.assign("a3", 2)
    assert [s.slot for s in a3.slots] == [8, 9]
    summary = wait_until(
        lambda: (got := _summary(c)) is not None and got.leased_slots == 10 and got,
        6.0,
        "a summary with 10 leased slots",
    )
    assert summary.free_slots == 0 and sum(summary.episodes.values()) == 24

    # restart: levels and leases come back; a2 (token present) keeps its slots, a3's
    # (gone while the service was down) are released after the grace period
    before = c.state()
    assert c.service.stop() == 0
    c.drop_token("a3")
    saved = json.loads((c.service.run_dir / "curriculum_state.json").read_text())
    assert [s["actor"] for s in saved["slots"]] == ["a2"] * 8 + ["a3"] * 2
    c.service.start()
    c.wait_ready()
    after = c.state()
    assert [(s.slot, s.level, s.task, s.group) for s in after.slots] == [
        (s.slot, s.level, s.task, s.group) for s in before.slots
    ]
    assert after.counters == before.counters
    st = c.state_when(lambda s: not s.unconfirmed, "leases to settle", timeout=8.0)
    assert {s.slot for s in st.slots if s.actor == "a2"} == set(levels)
    assert len(st.slots) == 8  # a3's slots never ran an episode: they went away
    assert c.assign("a2", 8) == a2  # re-requesting after the restart: same slots

    text = c.service.metrics()
    for terrain, task in (("flat", 0), ("gap", 3)):
        lv = [s.level for s in st.slots if s.task == task]
        mean = _metric(text, "curriculum_level_mean", run=RUN, terrain=terrain)
        assert mean == pytest.approx(sum(lv) / len(lv))
    log = c.service_log()
    assert "restored 10 slots" in log and "actor a3 did not come back" in log


def _metric(text: str, name: str, **labels: str) -> float | None:
    """The value of one series in Prometheus text (labels as the client writes them: sorted)."""
    series = name + "{" + ",".join(f'{k}="{v}"' for k, v in sorted(labels.items())) + "} "
    for line in text.splitlines():
        if line.startswith(series):
            return float(line[len(series) :])
    return None


def _summary(c: Cluster) -> CurriculumSummary | None:
    """The next summary the service publishes (None if none within 3 s)."""
    got: list[CurriculumSummary] = []

    def on_summary(sample: zenoh.Sample) -> None:
        raw = sample.payload.to_bytes()
        got.append(decode(raw, CURRICULUM_SUMMARY, 1 << 26)[0])

    sub = c.client.declare_subscriber(c.keys.curriculum_summary, on_summary)
    try:
        end = time.monotonic() + 3.0
        while not got and time.monotonic() < end:
            time.sleep(0.05)
    finally:
        sub.undeclare()
    return got[-1] if got else None


def test_bad_messages_are_dropped_and_counted(cluster: Cluster) -> None:
    c, keys = cluster, cluster.keys
    slots = c.assign("a1", 4).slots
    key = keys.outcome("a1")

    def envelope(schema: int, header: object) -> bytes:
        msg = {"schema": schema, "kind": OUTCOMES.kind, "header": header, "arrays": {}}
        return msgpack.packb(msg, use_bin_type=True)

    good = Outcome(
        **slots[0].model_dump(), episode=0, success=False, failure=True, length=3, next_level=0
    )
    bad_task = {**good.model_dump(), "task": 42}
    s1 = session_of("a1")
    c.client.put(key, b"\xc1\xc1 definitely not msgpack")
    c.client.put(key, envelope(SCHEMA_VERSION + 7, {"actor": "a1", "session": s1, "outcomes": []}))
    c.client.put(key, c.outcomes("a1", [good] * 100))  # > limit
    c.client.put(key, envelope(SCHEMA_VERSION, {"actor": "a1", "session": s1,
                                                "outcomes": [bad_task]}))  # fmt: skip
    c.client.put(key, encode(OUTCOMES, Outcomes(actor="zz", session=s1, outcomes=[good])))
    assert query(c.client, keys.assign, b"\x93garbage", 2.0) is None  # error reply
    assert query(c.client, keys.assign, None, 2.0) is None
    foreign = Outcome(
        slot=3000, episode=0, task=0, level=0, group=0, success=True, failure=False, length=1,
        next_level=1,
    )  # fmt: skip
    c.client.put(key, c.outcomes("a1", [good, foreign]))

    # still serving, and the good outcome was applied
    st = c.state_when(lambda s: sum(v.episodes for v in s.counters.values()), "the outcome")
    assert st.ignored == {"unknown_slot": 1}
    assert c.assign("a1", 4).slots[1:] == slots[1:]

    want = [
        ("outcomes", "not_msgpack"),
        ("outcomes", "schema_version"),
        ("outcomes", "too_large"),
        ("outcomes", "bad_header"),
        ("outcomes", "actor_mismatch"),
        ("assign", "not_msgpack"),
        ("assign", "empty"),
    ]

    def all_counted() -> str | None:
        text = c.service.metrics()
        lines = [ln for ln in text.splitlines() if ln.startswith("curriculum_messages_dropped")]
        ok = all(
            any(f'channel="{ch}"' in ln and f'reason="{r}"' in ln for ln in lines) for ch, r in want
        )
        return text if ok else None

    text = wait_until(all_counted, 5.0, "the drop counters")
    for terrain in ("flat", "ascend", "descend", "gap", "climb_up", "climb_down"):
        assert _metric(text, "curriculum_level_mean", run=RUN, terrain=terrain) == 0.0
    assert _metric(text, "curriculum_slots_leased", run=RUN) == 4.0
    assert _metric(text, "curriculum_slots", level="0", run=RUN, terrain="flat") == 1.0
    assert _metric(text, "curriculum_outcomes_ignored_total", reason="unknown_slot", run=RUN) == 1
    failures = _metric(
        text, "curriculum_episodes_total", outcome="failure", run=RUN, terrain="flat"
    )
    assert failures == 1.0
    assert c.service.proc is not None and c.service.proc.poll() is None


def test_cli_flags_override_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    from services.curriculum.__main__ import parse_args

    monkeypatch.setenv("CTS_ROUTER", "tcp/10.0.0.1:7447")
    monkeypatch.setenv("CTS_RUN_DIR", "/tmp/env-run")
    monkeypatch.setenv("CTS_METRICS_PORT", "9200")
    with pytest.raises(SystemExit):  # neither credentials nor --insecure
        parse_args(["--config", "x.yaml"])
    a = parse_args(["--config", "x.yaml", "--insecure"])
    assert (a.router, a.run_dir, a.metrics_port) == (
        "tcp/10.0.0.1:7447",
        Path("/tmp/env-run"),
        9200,
    )
    a = parse_args(
        [
            "--config",
            "x.yaml",
            "--router",
            "tcp/127.0.0.1:1",
            "--run-dir",
            "r",
            "--metrics-port",
            "0",
            "--insecure",
        ]
    )
    assert (a.router, a.run_dir, a.metrics_port) == ("tcp/127.0.0.1:1", Path("r"), 0)
    monkeypatch.setenv("CTS_METRICS_PORT", "nope")
    with pytest.raises(SystemExit):
        parse_args(["--config", "x.yaml", "--insecure"])


def test_a_config_other_than_the_learners_is_refused_with_the_fields_named(
    cluster: Cluster,
) -> None:
    """A learner appears whose config differs in two fields: the service stops, exit 3."""
    from common.channels import CONFIG
    from common.messages import ConfigReply
    from cts.config import load_config

    c, keys = cluster, cluster.keys
    ours = load_config(c.service.config)
    theirs = ours.model_copy(update={"student_fraction": 0.5, "seed": ours.seed + 1})
    reply = encode(CONFIG, ConfigReply(config=theirs.model_dump(mode="json")))
    queryable = c.client.declare_queryable(keys.config, lambda q: q.reply(q.key_expr, reply))
    token = c.client.liveliness().declare_token(keys.alive("learner", "1234567890abcdef"))
    try:
        proc = c.service.proc
        assert proc is not None
        assert proc.wait(timeout=15) == 3
    finally:
        token.undeclare()
        queryable.undeclare()
    log = c.service_log()
    assert "differs from this service's in seed, student_fraction: refusing to run" in log


def test_the_learners_own_config_is_accepted(cluster: Cluster) -> None:
    from common.channels import CONFIG
    from common.messages import ConfigReply
    from cts.config import load_config

    c, keys = cluster, cluster.keys
    reply = encode(
        CONFIG, ConfigReply(config=load_config(c.service.config).model_dump(mode="json"))
    )
    asked = threading.Event()

    def answer(q: zenoh.Query) -> None:
        asked.set()
        q.reply(q.key_expr, reply)

    queryable = c.client.declare_queryable(keys.config, answer)
    token = c.client.liveliness().declare_token(keys.alive("learner", "1234567890abcdef"))
    try:
        assert asked.wait(10), "the service never asked for the learner's config"
        time.sleep(1.0)
        assert c.service.proc is not None and c.service.proc.poll() is None
        assert len(c.assign("a1", 2).slots) == 2  # still serving
    finally:
        token.undeclare()
        queryable.undeclare()


@pytest.mark.parametrize("damage", ["truncated", "deeply nested"])
def test_a_corrupt_state_file_starts_the_service_from_its_previous_good_copy(
    tmp_path: Path, damage: str
) -> None:
    from cts.config import load_config
    from cts.curriculum_state import CurriculumState

    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    router = zenoh.open(router_config(endpoint, None))
    service = Service(tmp_path, endpoint)
    path = service.run_dir / "curriculum_state.json"
    state = CurriculumState(load_config(service.config))
    state.lease("a1", 3)
    state.save(path)  # the good copy that the next save keeps as .prev
    state.lease("a2", 2)
    state.save(path)
    text = path.read_text()
    path.write_text(text[: len(text) // 2] if damage == "truncated" else "[" * 100_000)
    client = open_client(endpoint, None)
    try:
        service.start()
        c = Cluster(client, Keys(RUN), service)
        c.wait_ready()
        assert [s.actor for s in c.state().slots] == ["a1"] * 3
    finally:
        service.kill()
        client.close()
        router.close()
    log = service.log.read_text()
    assert "was corrupt" in log and "restored 3 slots" in log, log[-2000:]
    assert list(service.run_dir.glob("curriculum_state.json.corrupt-*"))


def test_a_failed_state_write_is_counted_and_logged_once_a_minute(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    import errno

    from common.atomic_file import WriteError
    from cts.config import make_config
    from services.curriculum import service as module

    svc = module.CurriculumService(make_config({"name": RUN}), tmp_path, "tcp/127.0.0.1:1",
                                   metrics_port=0)  # fmt: skip

    def full_disk(data, path) -> None:
        raise WriteError(path, OSError(errno.ENOSPC, "No space left on device"))

    monkeypatch.setattr(module, "save_json_atomic", full_disk)
    with caplog.at_level("ERROR"):
        assert svc._write(svc.state.to_dict()) is False
        assert svc._write(svc.state.to_dict()) is False
    assert svc.write_failures.labels(RUN, "enospc")._value.get() == 2
    assert len([r for r in caplog.records if "cannot write the curriculum state" in r.message]) == 1
    monkeypatch.undo()
    assert svc._write(svc.state.to_dict()) is True
