"""The distributed services as real processes on a real Zenoh router, loopback only.

One small cluster (router, learner, curriculum, two actors; mutual TLS with the run's
credentials, as users run it) serves the tests of this module in order: it trains,
survives malformed messages, loses an actor to SIGKILL and gets a new one, and has its
learner and its curriculum service restarted.
"""

from __future__ import annotations

import functools
import math
import os
import re
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import msgpack
import numpy as np
import pytest
from batches import random_batch
from prometheus_client.parser import text_string_to_metric_families
from waiting import wait_until

from common.channels import CURRICULUM_STATE, OUTCOMES, ROLLOUT
from common.credentials import Credentials, make_credentials
from common.keys import Keys
from common.messages import CurriculumStateMsg, RolloutHeader
from common.transport import RELIABLE, open_client, query
from common.wire import SCHEMA_VERSION, decode, encode
from cts.config import load_config
from cts.curriculum_state import CurriculumState

RUN = "cluster-test"
CONFIG = """
name: cluster-test
env:
  num_envs: 6
  sim:
    episode_length_s: 0.4
trainer:
  steps_per_env: 8
  save_interval: 2
  max_initial_level: 5
cluster:
  learner_batch_env_steps: 48
  max_message_bytes: 8000000
policy:
  privileged_hidden: [16]
  heightmap_hidden: [16]
  history_hidden: [16]
  router_hidden: [16]
  expert_hidden: [16]
  critic_hidden: [16]
  depth_channels: [2, 2, 2]
  depth_out: 8
  gru_hidden: 8
"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def scrape(port: int) -> dict[tuple[str, tuple], float]:
    """Every sample of a metrics endpoint: (name, sorted labels) -> value."""
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5) as r:
        text = r.read().decode()
    out = {}
    for fam in text_string_to_metric_families(text):
        for s in fam.samples:
            out[(s.name, tuple(sorted(s.labels.items())))] = s.value
    return out


def metric(port: int, name: str, **labels: str) -> float:
    """Sum of the samples of ``name`` whose labels include ``labels`` (0 if none)."""
    want = set(labels.items())
    try:
        samples = scrape(port)
    except OSError:
        return float("nan")
    return sum(v for (n, lab), v in samples.items() if n == name and want <= set(lab))


ACTORS = ("a1", "a2", "a3")  # each has an identity of its own


class Cluster:
    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.cfg = tmp / "run.yaml"
        self.cfg.write_text(CONFIG)
        self.run_dir = tmp / "run"
        self.creds = make_credentials(tmp / "credentials", actors=[*ACTORS, "intruder"])
        self.router = f"tls/127.0.0.1:{free_port()}"
        self.ports = {k: free_port() for k in ("learner", "curriculum", *ACTORS)}
        self.procs: dict[str, subprocess.Popen] = {}
        self.keys = Keys(RUN)

    def spawn(self, name: str) -> None:
        common = [
            "--config",
            str(self.cfg),
            "--run-dir",
            str(self.run_dir),
            "--router",
            self.router,
            "--credentials",
            str(self.creds),
        ]
        args = {
            "router": ["services.router", "--listen", self.router, *common[-2:]],
            "learner": ["services.learner", *common, "--metrics-port", str(self.ports["learner"])],
            "curriculum": [
                "services.curriculum",
                *common,
                "--metrics-port",
                str(self.ports["curriculum"]),
                "--lease-grace-s",
                "2",
            ],
        }.get(name) or [
            "services.actor",
            "--run",
            RUN,
            "--id",
            name,
            "--router",
            self.router,
            "--metrics-port",
            str(self.ports[name]),
            "--credentials",
            str(self.creds),
        ]
        log = open(self.tmp / f"{name}.log", "ab")
        env = dict(os.environ, PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1")
        self.procs[name] = subprocess.Popen(
            [sys.executable, "-m", *args], stdout=log, stderr=subprocess.STDOUT, env=env
        )

    def stop(self, name: str, sig: int = signal.SIGTERM) -> int:
        p = self.procs.pop(name)
        p.send_signal(sig)
        try:
            return p.wait(30)
        except subprocess.TimeoutExpired:
            p.kill()
            return p.wait()

    def log(self, name: str) -> str:
        return (self.tmp / f"{name}.log").read_text(errors="replace")

    def alive(self, name: str) -> bool:
        return name in self.procs and self.procs[name].poll() is None

    def iteration(self) -> float:
        return metric(self.ports["learner"], "learner_iteration")

    def state(self, session) -> CurriculumStateMsg:
        got = query(session, self.keys.curriculum_state, None, 5.0)
        assert got is not None, "no answer to the curriculum state query"
        msg, _ = decode(got, CURRICULUM_STATE, 1 << 24)
        return msg


@pytest.fixture(scope="module")
def cluster(tmp_path_factory) -> Iterator[Cluster]:
    c = Cluster(tmp_path_factory.mktemp("cluster"))
    try:
        c.spawn("router")
        time.sleep(0.5)
        for name in ("learner", "curriculum", "a1", "a2"):
            c.spawn(name)
        yield c
    finally:
        for name in list(c.procs):
            c.stop(name)


@pytest.fixture(scope="module")
def session(cluster: Cluster):
    """A client with the observer identity (it reads; it may put nothing)."""
    s = open_client(cluster.router, Credentials.load(cluster.creds, "observer"))
    yield s
    s.close()


@pytest.fixture(scope="module")
def actor_session(cluster: Cluster):
    """A client with an actor identity (of actor id ``intruder``), as a misbehaving actor
    machine has."""
    creds = Credentials.load(cluster.creds / "actors" / "intruder", "actor")
    s = open_client(cluster.router, creds)
    yield s
    s.close()


def test_cluster_trains_and_every_service_serves_curriculum_levels(cluster, session) -> None:
    def leased() -> dict[int, int]:
        if query(session, cluster.keys.curriculum_state, None, 1.0) is None:
            return {}  # not up yet
        return {s.slot: s.level for s in cluster.state(session).slots if s.actor}

    wait_until(lambda: len(leased()) == 12, 120, "both actors to lease their slots")
    # a new slot's level is drawn from 0..trainer.max_initial_level, seeded by its id
    fresh = CurriculumState(load_config(cluster.cfg))
    start = {a.slot: a.level for probe in ("p1", "p2") for a in fresh.lease(probe, 6)}
    assert len(set(start.values())) > 1
    wait_until(lambda: cluster.iteration() >= 3, 240, "3 learner iterations")
    lp = cluster.ports["learner"]
    for actor in ("a1", "a2"):  # both actors' data was used
        wait_until(
            lambda a=actor: metric(lp, "learner_rollouts_received_total", actor=a) > 0,
            60,
            f"a chunk of {actor} in an update",
        )
        assert metric(cluster.ports[actor], "actor_policy_version") >= 1  # took new weights
        # the learner's own per-actor figures (how remote actors show in Prometheus)
        assert metric(lp, "learner_actor_env_steps_total", actor=actor) >= 48
        assert metric(lp, "learner_actor_collect_seconds_total", actor=actor) > 0
    cp = cluster.ports["curriculum"]
    wait_until(lambda: metric(cp, "curriculum_episodes_total") > 0, 60, "outcomes")
    wait_until(
        lambda: any(
            s.level != start[s.slot] for s in cluster.state(session).slots if s.slot in start
        ),
        120,
        "a slot's level to change",
    )
    # the actors draw each next level as the episode ends: the service records every
    # outcome at the level the actor ran, none is stale and no level had to be resynced
    samples = scrape(cp)
    assert ("curriculum_level_resyncs_total", (("run", RUN),)) in samples  # the series exists
    assert metric(cp, "curriculum_outcomes_ignored_total") == 0
    assert metric(cp, "curriculum_level_resyncs_total") == 0
    for name, port in cluster.ports.items():
        if cluster.alive(name):
            samples = scrape(port)
            levels = [lab for (n, lab), _ in samples.items() if n.endswith("curriculum_level_mean")]
            assert {dict(lab)["terrain"] for lab in levels} >= {"flat", "gap"}, name


def test_a_shared_actor_identity_is_refused_unless_the_credentials_allow_it(
    cluster, session, actor_session, tmp_path
) -> None:
    """A certificate of the cluster's CA with the shared identity's name (common name
    ``actor``), made without ``--shared-actor``: the router grants it nothing."""
    from common.credentials import _issue, _load_ca, _write_cert, _write_key

    ca_key, ca = _load_ca(cluster.creds)
    key, cert = _issue(ca_key, ca, "actor", ["actor"], 1)
    _write_key(key, tmp_path / "actor.key")
    _write_cert(cert, tmp_path / "actor.pem")
    (tmp_path / "ca.pem").write_bytes((cluster.creds / "ca.pem").read_bytes())
    shared = open_client(cluster.router, Credentials.load(tmp_path, "actor"))
    try:
        tokens = [
            shared.liveliness().declare_token(cluster.keys.alive("actor", "shared", "1" * 16)),
            actor_session.liveliness().declare_token(
                cluster.keys.alive("actor", "intruder", "1" * 16)
            ),
        ]
        time.sleep(1.0)
        got = session.liveliness().get(f"{cluster.keys.root}/alive/actor/**", timeout=2.0)
        seen = [str(r.ok.key_expr) for r in got if r.ok is not None]
        weights = query(shared, cluster.keys.weights_latest, None, 2.0)
        for t in tokens:
            t.undeclare()
    finally:
        shared.close()
    assert cluster.keys.alive("actor", "intruder", "1" * 16) in seen  # its own identity
    assert not any("/shared/" in k for k in seen), seen
    assert weights is None  # not even the weights, which any actor may ask for


def test_malformed_messages_are_dropped_and_counted(cluster, actor_session) -> None:
    rollout_key, outcome_key = cluster.keys.rollout("intruder"), cluster.keys.outcome("intruder")
    bad_version = msgpack.packb(
        {"schema": SCHEMA_VERSION + 7, "kind": ROLLOUT.kind, "header": {}, "arrays": {}}
    )
    header = RolloutHeader(
        actor="intruder",
        session="0" * 16,
        chunk=0,
        policy_version=int(cluster.iteration()),
        num_steps=8,
        num_envs=1,
        num_students=0,
        seconds=0.0,
    )
    batch = random_batch(load_config(cluster.cfg), t=8, n=1, s=0)
    arrays = {f: getattr(batch, f).numpy() for f in batch.__dataclass_fields__}
    arrays["rewards"][3, 0] = np.nan  # everything else is a valid chunk
    put = functools.partial(actor_session.put, **RELIABLE)
    put(rollout_key, b"\x00garbage")
    put(rollout_key, bad_version)
    put(rollout_key, b"x" * 9_000_000)  # over cluster.max_message_bytes: Zenoh drops it
    put(rollout_key, encode(ROLLOUT, header, arrays))
    outcome = {
        "slot": 0,
        "task": 9,
        "level": 0,
        "group": 0,
        "success": True,
        "failure": False,
        "length": 5,
    }  # task 9 is no training task
    unknown_task = msgpack.packb(
        {
            "schema": SCHEMA_VERSION,
            "kind": OUTCOMES.kind,
            "arrays": {},
            "header": {"actor": "a1", "outcomes": [outcome]},
        }
    )
    put(outcome_key, b"\x01\x02")
    put(outcome_key, unknown_task)
    lp, cp = cluster.ports["learner"], cluster.ports["curriculum"]
    for reason in ("not_msgpack", "schema_version", "non_finite"):
        wait_until(
            lambda r=reason: (
                metric(lp, "learner_messages_dropped_total", channel="rollout", reason=r) >= 1
            ),
            20,
            f"learner drop {reason}",
        )
    for reason in ("not_msgpack", "bad_header"):  # garbage; an unknown task id
        wait_until(
            lambda r=reason: metric(cp, "curriculum_messages_dropped_total", reason=r) >= 1,
            60,
            f"curriculum drop {reason}",
        )
    before = cluster.iteration()
    wait_until(lambda: cluster.iteration() > before, 120, "training to go on")
    assert all(cluster.alive(n) for n in ("learner", "curriculum", "a1", "a2"))


def test_a_killed_actor_gives_its_slots_to_a_new_one(cluster, session) -> None:
    owned = {s.slot for s in cluster.state(session).slots if s.actor == "a2"}
    assert len(owned) == 6
    cluster.stop("a2", signal.SIGKILL)
    wait_until(
        lambda: all(s.actor is None for s in cluster.state(session).slots if s.slot in owned),
        60,
        "a2's slots back in the pool",
    )
    free = {s.slot: s.level for s in cluster.state(session).slots if s.slot in owned}
    before = cluster.iteration()
    wait_until(lambda: cluster.iteration() >= before + 2, 120, "the learner to go on with a1")
    cluster.spawn("a3")
    wait_until(
        lambda: {s.slot for s in cluster.state(session).slots if s.actor == "a3"} == owned,
        120,
        "a3 to lease a2's slots",
    )
    # they kept their levels in the pool and came to a3 with them: the levels a3 was handed,
    # from its log (the state may already hold a3's first outcomes: 0.4 s episodes)
    lease = re.compile(r"leased slots \(slot:level\) ([\d: ]+)\n")
    wait_until(lambda: lease.search(cluster.log("a3")) is not None, 30, "a3's lease in its log")
    leased = lease.search(cluster.log("a3"))
    assert leased is not None
    handed = dict(tuple(map(int, pair.split(":"))) for pair in leased.group(1).split())
    assert handed == free
    lp = cluster.ports["learner"]
    wait_until(
        lambda: metric(lp, "learner_rollouts_received_total", actor="a3") > 0,
        120,
        "a3's chunks in an update",
    )


def test_a_restarted_learner_resumes_and_actors_follow(cluster) -> None:
    wait_until(lambda: cluster.iteration() >= 2, 60, "a checkpoint")
    assert cluster.stop("learner") == 0
    saved = sorted((cluster.run_dir / "checkpoints").glob("model_*.pt"))[-1]
    at = int(saved.stem.split("_")[1])
    cluster.spawn("learner")
    wait_until(lambda: not math.isnan(cluster.iteration()), 120, "the new learner's metrics")
    assert cluster.iteration() >= at  # from its first scrape on: where it resumed, never 0
    wait_until(lambda: cluster.iteration() >= at + 2, 180, "iterations after the restart")
    assert f"resumed from {saved}" in cluster.log("learner")
    wait_until(
        lambda: metric(cluster.ports["a1"], "actor_policy_version") >= at + 1,
        60,
        "a1 to use the new learner's weights",
    )
    assert cluster.alive("a1") and cluster.alive("a3")


def test_a_restarted_curriculum_keeps_every_level(cluster, session) -> None:
    actors = [n for n in ("a1", "a3") if cluster.alive(n)]
    for name in actors:  # no outcomes while we compare
        cluster.procs[name].send_signal(signal.SIGSTOP)
    try:
        time.sleep(1.0)
        before = {s.slot: s.level for s in cluster.state(session).slots}
        assert cluster.stop("curriculum") == 0
        cluster.spawn("curriculum")
        wait_until(
            lambda: query(session, cluster.keys.curriculum_state, None, 1.0) is not None,
            60,
            "the curriculum to answer again",
        )
        assert {s.slot: s.level for s in cluster.state(session).slots} == before
    finally:
        for name in actors:
            cluster.procs[name].send_signal(signal.SIGCONT)
    before_it = cluster.iteration()
    wait_until(lambda: cluster.iteration() > before_it, 120, "training to go on")
    cp = cluster.ports["curriculum"]
    wait_until(
        lambda: metric(cp, "curriculum_episodes_total") > 0,
        120,
        "outcomes reaching the restarted service",
    )


def test_services_reconnect_to_a_restarted_router(cluster) -> None:
    before = cluster.iteration()
    assert cluster.stop("router") == 0
    time.sleep(2.0)
    cluster.spawn("router")
    wait_until(lambda: cluster.iteration() >= before + 2, 180, "training after the restart")
    assert all(cluster.alive(n) for n in ("learner", "curriculum", "a1", "a3"))
