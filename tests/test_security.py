"""The cluster's defences, on a real router with mutual TLS and access control and real
learner and curriculum processes, loopback only.

The attacker is a plain Zenoh client: without credentials, with another CA's, with an
actor identity of its own (``actors/eve``), or with the shared actor identity
(``actor-bundle``, which these credentials allow). What it may not do is refused by the
router (access control) or by the services (sender checks), and counted.
"""

from __future__ import annotations

import json
import logging
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh
from batches import random_batch
from test_cluster import CONFIG as CLUSTER_CONFIG
from test_cluster import free_port, metric
from waiting import wait_until

from common.channels import ASSIGN_REQUEST, ASSIGNMENTS, CURRICULUM_STATE, OUTCOMES, ROLLOUT
from common.credentials import Credentials, add_actors, make_credentials, revoke_actors
from common.keys import Keys
from common.messages import AssignRequest, Outcome, Outcomes, RolloutHeader
from common.transport import RELIABLE, open_client, query, query_reply, wait_for
from common.wire import decode, encode
from cts.config import load_config
from cts.storage.checkpoint import list_checkpoints, load_checkpoint, non_finite_keys

RUN = "security-test"
CONFIG = CLUSTER_CONFIG.replace("name: cluster-test", f"name: {RUN}")  # the same tiny run
S1, S2 = "1111111111111111", "2222222222222222"  # two actor session ids
IDENTITIES = ["eve", "bob"]  # actor ids with identities of their own
RSS_BOUND_MIB = 200  # what a service's resident memory may grow by under the bombs


class Secure:
    """A router (TLS, access control), a learner and a curriculum service as processes."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.cfg_path = tmp / "run.yaml"
        self.cfg_path.write_text(CONFIG)
        self.cfg = load_config(self.cfg_path)
        # the shared actor identity too: what it may not do is refused by the services
        self.creds = make_credentials(tmp / "credentials", actors=IDENTITIES, shared_actor=True)
        self.port = free_port()
        self.router = f"tls/127.0.0.1:{self.port}"
        self.ports = {"learner": free_port(), "curriculum": free_port()}
        self.procs: dict[str, subprocess.Popen] = {}
        self.keys = Keys(RUN)

    def command(self, name: str, run_dir: Path | None = None, port: int = 0) -> list[str]:
        run = ["--config", str(self.cfg_path), "--run-dir", str(run_dir or self.tmp / "run")]
        security = ["--router", self.router, "--credentials", str(self.creds)]
        return {
            "router": ["services.router", "--listen", self.router, *security[2:]],
            "learner": ["services.learner", *run, *security, "--metrics-port", str(port)],
            "curriculum": ["services.curriculum", *run, *security, "--metrics-port", str(port)],
        }[name]

    def spawn(self, name: str, *args: str, log: str | None = None) -> subprocess.Popen:
        args = args or tuple(self.command(name, port=self.ports.get(name, 0)))
        cmd = [sys.executable, "-m", *args]
        out = open(self.tmp / f"{log or name}.log", "ab")
        env = dict(os.environ, PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1")
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=env)
        self.procs[log or name] = proc
        return proc

    def log(self, name: str) -> str:
        return (self.tmp / f"{name}.log").read_text(errors="replace")

    def client(self, role: str) -> zenoh.Session:
        return open_client(self.router, Credentials.load(self.creds, role))

    def drops(self, service: str, channel: str, reason: str) -> float:
        name = f"{service}_messages_dropped_total"
        return metric(self.ports[service], name, channel=channel, reason=reason)

    def rss_mib(self, name: str) -> float:
        status = Path(f"/proc/{self.procs[name].pid}/status").read_text()
        kb = next(int(ln.split()[1]) for ln in status.splitlines() if ln.startswith("VmRSS"))
        return kb / 1024


@pytest.fixture(scope="module")
def secure(tmp_path_factory) -> Iterator[Secure]:
    c = Secure(tmp_path_factory.mktemp("secure"))
    try:
        c.spawn("router")
        time.sleep(0.5)
        c.spawn("learner")
        c.spawn("curriculum")
        observer = c.client("observer")
        try:
            for key, name in ((c.keys.curriculum_state, "curriculum"), (c.keys.config, "learner")):
                got = wait_for(observer, key, None, 90.0)
                assert got is not None, c.log(name)
        finally:
            observer.close()
        yield c
    finally:
        for proc in c.procs.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for proc in c.procs.values():
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                proc.kill()


@pytest.fixture(scope="module")
def observer(secure: Secure) -> Iterator[zenoh.Session]:
    s = secure.client("observer")
    yield s
    s.close()


@pytest.fixture(scope="module")
def intruder(secure: Secure) -> Iterator[zenoh.Session]:
    """A client holding the actor identity, as any actor machine does."""
    s = secure.client("actor")
    yield s
    s.close()


def _open_once(config: dict) -> zenoh.Session:
    """One attempt to open a client session (raises ``zenoh.ZError`` if refused)."""
    base = {
        "mode": "client",
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
    }
    return zenoh.open(zenoh.Config.from_json5(json.dumps({**base, **config})))


def _connect(endpoint: str, tls: dict | None = None) -> dict:
    cfg: dict = {
        "connect": {
            "endpoints": [endpoint],
            "timeout_ms": {"client": 1500},
            "exit_on_failure": {"client": True},
        }
    }
    if tls:
        cfg["transport"] = {"link": {"tls": tls}}
    return cfg


def _chunk(secure: Secure, actor: str, session: str, number: int, **over: float) -> bytes:
    """A valid rollout chunk of 6 envs (2 of them students) at the learner's version."""
    batch = random_batch(secure.cfg, t=8, n=6, s=2, seed=number)
    arrays = {f: getattr(batch, f).numpy() for f in batch.__dataclass_fields__}
    for name, value in over.items():
        arrays[name] = np.full_like(arrays[name], value)
    version = int(metric(secure.ports["learner"], "learner_iteration"))
    header = RolloutHeader(
        actor=actor, session=session, chunk=number, policy_version=version, num_steps=8,
        num_envs=6, num_students=2, seconds=1.0,
    )  # fmt: skip
    return encode(ROLLOUT, header, arrays)


def _assign(client: zenoh.Session, keys: Keys, actor: str, session: str, n: int = 4):
    req = AssignRequest(actor=actor, session=session, num_slots=n)
    return query_reply(client, keys.assign, encode(ASSIGN_REQUEST, req), 3.0)


# ---------------------------------------------------------------------- who may connect
def test_a_client_without_our_credentials_cannot_connect(secure: Secure, tmp_path) -> None:
    ca = str(secure.creds / "ca.pem")
    with pytest.raises(zenoh.ZError):  # TLS, but no client certificate
        _open_once(_connect(secure.router, {"root_ca_certificate": ca}))
    with pytest.raises(zenoh.ZError):  # plain TCP to the TLS port
        _open_once(_connect(f"tcp/127.0.0.1:{secure.port}"))
    other = make_credentials(tmp_path / "other")  # a certificate of another CA
    with pytest.raises(zenoh.ZError):
        _open_once(_connect(secure.router, {
            "root_ca_certificate": ca, "enable_mtls": True,
            "connect_certificate": str(other / "actor.pem"),
            "connect_private_key": str(other / "actor.key"),
        }))  # fmt: skip
    ours = _open_once(_connect(secure.router, {
        "root_ca_certificate": ca, "enable_mtls": True,
        "connect_certificate": str(secure.creds / "actor.pem"),
        "connect_private_key": str(secure.creds / "actor.key"),
    }))  # fmt: skip
    ours.close()


# ---------------------------------------------------------------------- what an actor may do
def test_an_actor_identity_cannot_act_as_learner_or_curriculum(
    secure: Secure, observer: zenoh.Session, intruder: zenoh.Session
) -> None:
    k = secure.keys
    heard: list[bytes] = []
    subs = [
        observer.declare_subscriber(key, lambda s: heard.append(s.payload.to_bytes()))
        for key in (k.weights, k.curriculum_summary, k.progress)
    ]
    queryables = [
        intruder.declare_queryable(key, lambda q: q.reply(q.key_expr, b"forged answer"))
        for key in (k.config, k.weights_latest, k.assign, k.curriculum_state)
    ]
    fake_learner = intruder.liveliness().declare_token(k.alive("learner", S2))
    fake_curriculum = intruder.liveliness().declare_token(k.alive("curriculum", S2))
    stolen: list[bytes] = []
    spy = intruder.declare_subscriber(f"{k.root}/**", lambda s: stolen.append(s.payload.to_bytes()))
    try:
        time.sleep(0.5)
        for key in (k.weights, k.curriculum_summary, k.progress):
            intruder.put(key, b"forged put")
        other = secure.client("actor")
        try:
            other.put(k.rollout("someone"), b"another actor's chunk")
            answers = [
                r.ok.payload.to_bytes()
                for key in (k.config, k.weights_latest, k.curriculum_state)
                for r in observer.get(key, timeout=2.0)
                if r.ok is not None
            ]
            got, _ = query_reply(other, k.assign, b"x", 2.0)
        finally:
            other.close()
        tokens = [
            str(r.ok.key_expr)
            for r in observer.liveliness().get(f"{k.root}/alive/**", timeout=2.0)
            if r.ok
        ]
        time.sleep(1.0)
    finally:
        for e in (*subs, *queryables, fake_learner, fake_curriculum, spy):
            e.undeclare()
    assert b"forged put" not in heard  # the observer heard the real services only
    assert heard  # ... which do publish
    assert answers and b"forged answer" not in answers  # the real learner and service answer
    assert got != b"forged answer"
    assert not any(t.endswith(S2) for t in tokens), tokens
    assert b"another actor's chunk" not in stolen  # actors do not hear one another


# ---------------------------------------------------------------------- an identity per actor
def _identity(secure: Secure, actor: str) -> zenoh.Session:
    """A client with the identity of actor id ``actor``."""
    return open_client(secure.router, Credentials.load(secure.creds / "actors" / actor, "actor"))


def _drops(secure: Secure, service: str, channel: str) -> float:
    """All of a service's drops on ``channel``, whatever the reason."""
    name = f"{service}_messages_dropped_total"
    return metric(secure.ports[service], name, channel=channel)


def _tokens(observer: zenoh.Session, keys: Keys) -> list[str]:
    got = observer.liveliness().get(f"{keys.root}/alive/actor/**", timeout=2.0)
    return [str(r.ok.key_expr) for r in got if r.ok is not None]


def test_an_actor_identity_speaks_for_its_own_actor_id_only(
    secure: Secure, observer: zenoh.Session
) -> None:
    k = secure.keys
    eve = _identity(secure, "eve")
    entities = []
    try:
        entities += [
            eve.liveliness().declare_token(k.alive("actor", "eve", S1)),
            eve.liveliness().declare_token(k.alive("actor", "bob", S1)),  # another id's
            eve.liveliness().declare_token(f"{k.root}/alive/actor/eve/*"),  # a wildcard
        ]
        time.sleep(1.0)
        tokens = _tokens(observer, k)
        assert k.alive("actor", "eve", S1) in tokens
        assert not any("/bob/" in t for t in tokens), tokens
        for service in ("learner", "curriculum"):  # its own id's wildcard: the services
            wait_until(lambda s=service: secure.drops(s, "liveliness", "wildcard_key") >= 1,
                       20, f"the {service}'s wildcard_key drop")  # fmt: skip

        # bob's keys and wildcard keys never reach a service; eve's own key does
        rollouts, outcomes = (
            _drops(secure, "learner", "rollout"),
            _drops(secure, "curriculum", "outcomes"),
        )
        bobs = encode(OUTCOMES, Outcomes(actor="bob", session=S1, outcomes=[]))
        for key in (k.rollout("bob"), f"{k.root}/rollout/*", f"{k.root}/**"):
            eve.put(key, _chunk(secure, "bob", S1, 0), **RELIABLE)
        for key in (k.outcome("bob"), f"{k.root}/outcomes/*"):
            eve.put(key, b"\x00" + bobs, **RELIABLE)
        eve.put(k.rollout("eve"), _chunk(secure, "eve", S2, 0), **RELIABLE)  # no token: S2
        eve.put(k.outcome("eve"), b"\x00", **RELIABLE)  # not msgpack
        # her own id under any run: the router's rule lets it through, the services do not
        eve.put("cts/*/rollout/eve", _chunk(secure, "eve", S1, 1), **RELIABLE)
        eve.put("cts/*/outcomes/eve", bobs, **RELIABLE)
        wait_until(lambda: _drops(secure, "learner", "rollout") >= rollouts + 2, 20, "eve's chunks")
        wait_until(lambda: _drops(secure, "curriculum", "outcomes") >= outcomes + 2, 20,
                   "eve's outcomes")  # fmt: skip
        time.sleep(1.0)  # what the router let through has arrived by now
        assert _drops(secure, "learner", "rollout") == rollouts + 2
        assert _drops(secure, "curriculum", "outcomes") == outcomes + 2
        assert secure.drops("learner", "rollout", "wildcard_key") == 1
        assert secure.drops("curriculum", "outcomes", "wildcard_key") == 1
        assert metric(secure.ports["learner"], "learner_rollouts_received_total", actor="bob") == 0

        # slots: bob has no live token (eve cannot declare one); eve's own lease is served
        assert _assign(eve, k, "bob", S1) == (None, b"no_token")
        got, err = _assign(eve, k, "eve", S1)
        assert err is None and len(decode(got, ASSIGNMENTS, 1 << 20)[0].slots) == 4
    finally:
        for e in entities:
            e.undeclare()
        eve.close()


def _pool(secure: Secure) -> tuple[float, ...]:
    """Free and leased slots and the level figures, as the curriculum's metrics show them."""
    cp = secure.ports["curriculum"]
    names = ("curriculum_slots_free", "curriculum_slots_leased", "curriculum_level_mean",
             "curriculum_slots")  # fmt: skip
    return tuple(metric(cp, n) for n in names)


def test_a_lease_attack_leaves_the_pool_and_the_level_metric_as_they_were(
    secure: Secure, intruder: zenoh.Session
) -> None:
    """The shared identity's attack: 64 made-up actor ids, each asking for far more slots
    than an actor runs, then for all it may; a real actor is served meanwhile, and once the
    made-up ids are gone the pool and the level figures are what they were."""
    k, per_actor = secure.keys, secure.cfg.env.num_envs
    before = _pool(secure)
    tokens = [intruder.liveliness().declare_token(k.alive("actor", f"fake{i}", S1))
              for i in range(64)]  # fmt: skip
    bob = _identity(secure, "bob")
    try:
        time.sleep(1.0)
        for i in range(64):
            assert _assign(intruder, k, f"fake{i}", S1, 4096) == (None, b"too_many_slots")
            got, err = _assign(intruder, k, f"fake{i}", S1, per_actor)
            assert err is None, err
        assert _pool(secure)[1] == before[1] + 64 * per_actor
        bobs = bob.liveliness().declare_token(k.alive("actor", "bob", S2))
        time.sleep(0.5)
        got, err = _assign(bob, k, "bob", S2, per_actor)  # a real actor is served meanwhile
        assert err is None and len(decode(got, ASSIGNMENTS, 1 << 20)[0].slots)
        assert _assign(bob, k, "bob", S2, per_actor + 1) == (None, b"too_many_slots")
        bobs.undeclare()
    finally:
        for t in tokens:
            t.undeclare()
        bob.close()
    wait_until(lambda: _pool(secure) == before, 20, f"the pool as before ({before})")


# ---------------------------------------------------------------------- what the services refuse
def test_forged_replayed_and_duplicated_messages_are_refused_and_counted(
    secure: Secure, intruder: zenoh.Session
) -> None:
    k, lp, cp = secure.keys, secure.ports["learner"], secure.ports["curriculum"]
    put = lambda key, payload: intruder.put(key, payload, **RELIABLE)  # noqa: E731
    victim = intruder.liveliness().declare_token(k.alive("actor", "victim", S1))
    time.sleep(0.5)
    # the victim's own chunk is taken and trains
    put(k.rollout("victim"), _chunk(secure, "victim", S1, 0))
    wait_until(lambda: metric(lp, "learner_rollouts_received_total", actor="victim") >= 1, 60,
               "the victim's chunk in an update")  # fmt: skip
    put(k.rollout("victim"), _chunk(secure, "victim", S1, 0))  # sent again
    put(k.rollout("victim"), _chunk(secure, "victim", S2, 1))  # a session with no token
    put(k.rollout("victim"), _chunk(secure, "intruder", S1, 2))  # another actor's key
    for reason in ("duplicate", "no_token", "actor_mismatch"):
        wait_until(lambda r=reason: secure.drops("learner", "rollout", r) >= 1, 20,
                   f"the learner's {reason} drop")  # fmt: skip

    # a second process claiming the victim's id: its chunks and its lease are refused
    twin = intruder.liveliness().declare_token(k.alive("actor", "victim", S2))
    time.sleep(0.5)
    put(k.rollout("victim"), _chunk(secure, "victim", S2, 3))
    wait_until(lambda: secure.drops("learner", "rollout", "id_in_use") >= 1, 20, "id_in_use")
    assert _assign(intruder, k, "victim", S2) == (None, b"id_in_use")

    # a lease needs its holder's token: the pool does not grow for a tokenless actor
    leased = metric(cp, "curriculum_slots_leased")
    assert _assign(intruder, k, "ghost", S2) == (None, b"no_token")
    got, err = _assign(intruder, k, "victim", S1)
    assert err is None
    slots = decode(got, ASSIGNMENTS, 1 << 20)[0].slots
    assert metric(cp, "curriculum_slots_leased") == leased + 4

    # outcomes: applied once; the same message again is a replay
    outs = [
        Outcome(**s.model_dump(), episode=i, success=True, failure=False, length=5,
                next_level=min(s.level + 1, 5))
        for i, s in enumerate(slots)
    ]  # fmt: skip
    msg = encode(OUTCOMES, Outcomes(actor="victim", session=S1, outcomes=outs))
    put(k.outcome("victim"), msg)
    wait_until(lambda: metric(cp, "curriculum_episodes_total") >= 4, 20, "the outcomes")
    put(k.outcome("victim"), msg)
    forged = encode(OUTCOMES, Outcomes(actor="victim", session=S2, outcomes=outs))
    put(k.outcome("victim"), forged)  # the twin's
    wait_until(lambda: secure.drops("curriculum", "outcomes", "replay") >= 4, 20, "replays")
    wait_until(lambda: secure.drops("curriculum", "outcomes", "id_in_use") >= 1, 20, "twin")
    assert metric(cp, "curriculum_episodes_total") == 4
    twin.undeclare()
    victim.undeclare()


def test_per_actor_counters_move_only_for_the_chunks_used(
    secure: Secure, intruder: zenoh.Session
) -> None:
    """Chunks refused (a bool byte that is neither 0 nor 1; a version the learner has not
    made; a batch check after decoding) leave the learner's per-actor figures where they
    were, and none of them trains."""
    k, lp = secure.keys, secure.ports["learner"]
    reasons = ("bad_array", "future_version", "invalid")
    before = {r: secure.drops("learner", "rollout", r) for r in reasons}
    token = intruder.liveliness().declare_token(k.alive("actor", "counted", S1))
    try:
        time.sleep(0.5)
        batch = random_batch(secure.cfg, t=8, n=6, s=2, seed=1)
        arrays = {f: getattr(batch, f).numpy() for f in batch.__dataclass_fields__}
        header = RolloutHeader(
            actor="counted", session=S1, chunk=0, policy_version=10**6, num_steps=8,
            num_envs=6, num_students=2, seconds=1.0,
        )  # fmt: skip
        intruder.put(k.rollout("counted"), encode(ROLLOUT, header, arrays), **RELIABLE)
        version = int(metric(lp, "learner_iteration"))
        undefined = {**arrays, "dones": arrays["dones"].copy()}
        undefined["dones"].view(np.uint8)[0, 0] = 2
        header = header.model_copy(update={"chunk": 1, "policy_version": version})
        intruder.put(k.rollout("counted"), encode(ROLLOUT, header, undefined), **RELIABLE)
        wait_until(lambda: secure.drops("learner", "rollout", "bad_array") > before["bad_array"],
                   20, "the undefined bool's drop")  # fmt: skip
        arrays["timeouts"][:] = True
        arrays["dones"][:] = False  # a time-out that is not an end: refused as a batch
        version = int(metric(lp, "learner_iteration"))
        header = header.model_copy(update={"chunk": 2, "policy_version": version})
        intruder.put(k.rollout("counted"), encode(ROLLOUT, header, arrays), **RELIABLE)
        for reason in reasons[1:]:  # the chunk from the future; the one refused as a batch
            wait_until(lambda r=reason: secure.drops("learner", "rollout", r) > before[r], 60,
                       f"the {reason} drop")  # fmt: skip
    finally:
        token.undeclare()
    for name in ("learner_actor_env_steps_total", "learner_actor_collect_seconds_total",
                 "learner_rollouts_received_total"):  # fmt: skip
        assert metric(lp, name, actor="counted") == 0, name


def test_huge_values_leave_the_learner_training_and_its_checkpoint_finite(
    secure: Secure, intruder: zenoh.Session
) -> None:
    k, lp = secure.keys, secure.ports["learner"]
    token = intruder.liveliness().declare_token(k.alive("actor", "huge", S1))
    time.sleep(0.5)
    put = lambda payload: intruder.put(k.rollout("huge"), payload, **RELIABLE)  # noqa: E731
    put(_chunk(secure, "huge", S1, 0, rewards=1e36))
    wait_until(lambda: secure.drops("learner", "rollout", "out_of_range") >= 1, 20, "the drop")
    before = metric(lp, "learner_iteration")
    for n in (1, 2, 3):
        put(_chunk(secure, "huge", S1, n))
    wait_until(lambda: metric(lp, "learner_iteration") >= before + 2, 60, "two normal updates")
    assert metric(lp, "learner_bad_batches_total") == 0
    token.undeclare()
    ckpts = list_checkpoints(secure.tmp / "run" / "checkpoints")
    assert ckpts, "the learner saves every 2 iterations"
    assert non_finite_keys(load_checkpoint(ckpts[-1])["algorithm"]) == []


def test_bombs_leave_every_service_answering_with_bounded_memory(
    secure: Secure, observer: zenoh.Session, intruder: zenoh.Session
) -> None:
    """Nested empty lists, a 50 MB payload and a flood of 1,000 messages on each channel an
    actor may use: every service still answers, and the resident memory of the router, the
    learner and the curriculum service each grows by less than ``RSS_BOUND_MIB``."""
    k = secure.keys
    rss = {n: secure.rss_mib(n) for n in ("router", "learner", "curriculum")}
    nested = msgpack.packb([[[]] * 1000] * 4000)  # ~4 MiB of empty lists
    for key in (k.rollout("bomber"), k.outcome("bomber")):
        intruder.put(key, nested, **RELIABLE)
        intruder.put(key, b"\x00" * 50_000_000, **RELIABLE)
        for i in range(1000):
            intruder.put(key, msgpack.packb({"schema": 1, "kind": "x", "n": i}))
    for _ in range(50):
        intruder.get(k.assign, payload=nested, timeout=1.0)
    time.sleep(3.0)
    assert query(observer, k.config, None, 5.0) is not None  # the learner answers
    got = query(observer, k.curriculum_state, None, 5.0)
    assert got is not None  # the curriculum service answers
    decode(got, CURRICULUM_STATE, 1 << 26)
    for name, before in rss.items():
        grown = secure.rss_mib(name) - before
        print(f"{name}: resident memory {before:.0f} MiB, grew by {grown:.0f} MiB")
        assert grown < RSS_BOUND_MIB, f"{name}: resident memory grew by {grown:.0f} MiB"
    assert all(
        p.poll() is None
        for n, p in secure.procs.items()
        if n in ("router", "learner", "curriculum")
    )


# ---------------------------------------------------------------------- one of each
def test_a_second_learner_or_curriculum_service_refuses_to_start(secure: Secure) -> None:
    """Even with the live one's metrics port: the second binds nothing before it checks."""
    for name in ("learner", "curriculum"):
        cmd = secure.command(name, secure.tmp / f"second-{name}", port=secure.ports[name])
        proc = secure.spawn(name, *cmd, log=f"second-{name}")
        assert proc.wait(120) == 3, secure.log(f"second-{name}")
        assert "already running" in secure.log(f"second-{name}")
    assert not (secure.tmp / "second-curriculum" / "curriculum_state.json").exists()
    assert secure.procs["learner"].poll() is None and secure.procs["curriculum"].poll() is None


def test_an_actor_whose_id_is_in_use_stops(secure: Secure, intruder: zenoh.Session) -> None:
    token = intruder.liveliness().declare_token(secure.keys.alive("actor", "taken", S1))
    try:
        time.sleep(0.5)
        proc = secure.spawn(
            "actor", "services.actor", "--run", RUN, "--id", "taken", "--router",
            secure.router, "--credentials", str(secure.creds / "actor-bundle"), log="taken",
        )  # fmt: skip
        assert proc.wait(180) == 3, secure.log("taken")
    finally:
        token.undeclare()
    assert "already used by a live actor" in secure.log("taken")


# ---------------------------------------------------------------------- the actor's side
def _bare_actor():
    """An actor service that is not started, with a policy and a window: enough to take and
    swap in weights. Returns it and a learner policy of the same config."""
    from batches import small_config

    from cts.modules.cts_policy import CTSPolicy
    from services.actor.pacing import ChunkWindow
    from services.actor.service import ActorService

    cfg = small_config()
    actor = ActorService("a1", cfg.name, "tcp/127.0.0.1:1")
    actor.cfg, actor.window = cfg, ChunkWindow(ahead=1)
    actor.policy = CTSPolicy(cfg.policy, cfg.env).eval()
    actor._shapes = {n: (t.dtype, tuple(t.shape)) for n, t in actor.policy.state_dict().items()}
    return actor, CTSPolicy(cfg.policy, cfg.env)


def test_an_actor_takes_weights_only_from_a_live_learner_and_never_older() -> None:
    from services.learner.service import weights_message

    actor, learner = _bare_actor()

    def offer(session: str, version: int) -> int:
        actor._take_weights(weights_message(learner, session, version), "published")
        actor._swap_weights()
        return actor.version

    assert offer(S1, 5) == -1  # no live token of that learner session
    actor._learners.add(S1)
    assert offer(S1, 5) == 5
    assert offer(S1, 5) == 5  # a republish of the same version
    assert offer(S1, 3) == 5  # older weights of the same session
    actor._learners.add(S2)  # a restarted learner, resumed from an older checkpoint
    assert offer(S2, 2) == 2
    actor._learners.discard(S1)  # the old learner's token went away
    assert offer(S1, 9) == 2
    drops = actor.drops.counts()
    assert drops[("weights", "unknown_learner")] == 2 and drops[("weights", "old_version")] == 1


def test_published_weights_used_late_are_logged_at_most_once_a_while(caplog, monkeypatch) -> None:
    from services.learner.service import weights_message

    actor, learner = _bare_actor()
    actor._learners.add(S1)
    real_time = time.time

    def swap(version: int, late_s: float, route: str = "published") -> None:
        actor._take_weights(weights_message(learner, S1, version), route)
        with monkeypatch.context() as m:
            m.setattr(time, "time", lambda: real_time() + late_s)
            actor._swap_weights()

    gauge = actor.metrics.weights_delay.labels(*actor.metrics.labels)
    with caplog.at_level(logging.INFO, logger="actor"):
        swap(1, 0.0)
        assert "in use" not in caplog.text  # a prompt swap says nothing
        swap(2, 5.0, "queried")  # the learner's latest, however long ago it was made
        assert "in use" not in caplog.text and gauge._value.get() < 1.0
        swap(3, 3.0)
        assert "weights v3 in use 3.0" in caplog.text and gauge._value.get() >= 3.0
        caplog.clear()
        swap(4, 3.0)  # within drop_log_s of the last note: counted, not logged
        assert "in use" not in caplog.text
        actor._late_logged_at -= actor.drops.interval  # the interval has passed
        swap(5, 2.0)
        assert "weights v5 in use 2.0" in caplog.text and "2 late swaps" in caplog.text


# ---------------------------------------------------------------------- links held half-open
# What a real client may wait for the router, s, while links are held half-open. Insiders:
# links that finish TLS with an actor certificate and then say nothing (measured 5.3 s with
# the router's settings, 12.8 s with Zenoh's own: ``bench_half_open.py``). Outsiders: TCP
# links that never start TLS and garbage, which cost 0.1 s each when their handshake fails
# (Zenoh's TLS listener pauses that long after each), whatever the settings: the report's
# 64 idle and 8 garbage links, measured 6.9 s; the bound allows 3 s more than their 7.2 s.
HALF_OPEN = {
    "insiders": ({"tls": 200}, 9.0),
    "outsiders": ({"tcp": 64, "garbage": 8}, 0.1 * 72 + 3.0),
}


def _hold_links(port: int, creds: Path, links: dict[str, int]) -> list:
    """Open and hold ``links`` on the router's port, by kind: plain TCP that never starts
    TLS (``tcp``), garbage (``garbage``), or TLS finished with an actor certificate and
    then silence, so that no session ever opens (``tls``)."""
    import ssl

    tls = ssl.create_default_context(cafile=str(creds / "ca.pem"))
    tls.check_hostname = False
    eve = creds / "actors" / "eve"
    tls.load_cert_chain(eve / "actor.pem", eve / "actor.key")
    held: list = []

    def hold(kind: str) -> None:
        raw = socket.create_connection(("127.0.0.1", port), timeout=5)
        if kind == "garbage":
            raw.sendall(b"\x16\x03\x01" + bytes(200))
        held.append(tls.wrap_socket(raw, server_hostname="localhost") if kind == "tls" else raw)

    threads = [threading.Thread(target=hold, args=(k,)) for k, n in links.items()
               for _ in range(n)]  # fmt: skip
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return held


@pytest.mark.parametrize("who", sorted(HALF_OPEN))
def test_a_real_client_is_served_within_a_bound_while_links_are_held_half_open(
    secure: Secure, who: str
) -> None:
    """A router of its own (so that the other tests' clients do not see the stall), links
    held for 15 s (past the TLS handshakes' 10 s timeout and the router's 3 s accept
    timeout), a new real client every 0.3 s meanwhile."""
    links, bound_s = HALF_OPEN[who]
    port = free_port()
    router = f"tls/127.0.0.1:{port}"
    secure.spawn("router", "services.router", "--listen", router, "--credentials",
                 str(secure.creds), log=f"router-{who}")  # fmt: skip
    creds = Credentials.load(secure.creds, "observer")
    wait_until(lambda: _served(router, creds) is not None, 30, "the router")
    held = _hold_links(port, secure.creds, links)
    try:
        waits, end = [], time.monotonic() + 15.0
        while time.monotonic() < end:
            waits.append(_served(router, creds) or math.inf)
            time.sleep(0.3)
    finally:
        for link in held:
            link.close()
        secure.procs[f"router-{who}"].terminate()
    print(f"{who}: a real client served in at most {max(waits):.2f} s ({len(waits)} tries)")
    assert max(waits) < bound_s, waits


def _served(router: str, creds: Credentials) -> float | None:
    """Seconds until a new client session is open and the router has answered it (None:
    not within 30 s)."""
    t0 = time.monotonic()
    try:
        s = open_client(router, creds, stop=lambda: time.monotonic() - t0 > 30)
    except ConnectionError:
        return None
    try:
        list(s.liveliness().get(f"cts/{RUN}/alive/**", timeout=5.0))  # a router round trip
    finally:
        s.close()
    return time.monotonic() - t0


# ---------------------------------------------------------------------- identities come and go
def test_an_identity_added_or_revoked_takes_effect_with_every_service_up(
    secure: Secure, observer: zenoh.Session
) -> None:
    """Last in the module: each change reopens the router, which every client rides out."""
    k, lp = secure.keys, secure.ports["learner"]
    pids = {n: secure.procs[n].pid for n in ("router", "learner", "curriculum")}
    add_actors(secure.creds, ["carol"])
    carol = _identity(secure, "carol")
    try:
        token = carol.liveliness().declare_token(k.alive("actor", "carol", S1))
        wait_until(lambda: k.alive("actor", "carol", S1) in _tokens(observer, k), 30,
                   "carol's token, once the router took her identity")  # fmt: skip
        wait_until(lambda: query(observer, k.config, None, 2.0) is not None, 30, "the learner")
        for n in range(3):  # her chunks train (one chunk fills a batch of this tiny run)
            carol.put(k.rollout("carol"), _chunk(secure, "carol", S1, n), **RELIABLE)
        wait_until(lambda: metric(lp, "learner_rollouts_received_total", actor="carol") >= 1,
                   60, "carol's chunk in an update")  # fmt: skip

        revoke_actors(secure.creds, ["carol"])
        wait_until(lambda: k.alive("actor", "carol", S1) not in _tokens(observer, k), 30,
                   "carol's token gone with her identity")  # fmt: skip
        assert not (secure.creds / "actors" / "carol").exists()
        wait_until(lambda: query(observer, k.config, None, 2.0) is not None, 30, "the learner")
        used = metric(lp, "learner_rollouts_received_total", actor="carol")
        rollouts = _drops(secure, "learner", "rollout")
        for n in range(3, 6):
            carol.put(k.rollout("carol"), _chunk(secure, "carol", S1, n), **RELIABLE)
        time.sleep(3.0)
        assert metric(lp, "learner_rollouts_received_total", actor="carol") == used
        assert _drops(secure, "learner", "rollout") == rollouts  # refused at the router
        token.undeclare()
    finally:
        carol.close()
    assert {n: secure.procs[n].pid for n in pids} == pids
    assert all(secure.procs[n].poll() is None for n in pids)
    assert "reopening with the new access control" in secure.log("router")
