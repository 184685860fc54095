"""The curriculum service: owns the slot pool, leases slots to actors and applies the
curriculum rule to their episode outcomes, over Zenoh.

    cts/<run>/curriculum/assign               queryable: AssignRequest -> Assignments
    cts/<run>/outcomes/*                      subscriber: Outcomes -> checked, recorded
    cts/<run>/alive/actor/*/*                 liveliness (history): DELETE releases the slots
    cts/<run>/curriculum/state                queryable: CurriculumStateMsg (kind CURRICULUM_STATE)
    cts/<run>/curriculum/summary              pub: CurriculumSummary, every ~2 s and after changes
    cts/<run>/alive/curriculum/<session>      liveliness token of this service
    cts/<run>/alive/learner/*                 liveliness (history): PUT -> query config

Whenever a learner shows up, the service asks for the run's config (``config``) and refuses
to run on if it differs from its own: it logs every differing field and stops, and
``python -m services.curriculum`` exits with status 3. Slots laid out under another task
list or student fraction than the learner's would train the wrong envs without a sign.

The state (``cts.curriculum_state.CurriculumState``) is persisted to
``run_dir / cluster.curriculum_state`` at most every 0.5 s while it changes, and on exit;
it is restored at start, with restored leases unconfirmed until the actor shows its
liveliness token, asks again or sends outcomes (see ``cts.curriculum_state``'s
docstring), and released after ``lease_grace_s`` otherwise.

The actors draw each slot's next level by the curriculum rule themselves, as its episode
ends, so that it applies to the very next episode; their outcomes carry it, and the service
checks that the rule could have made that move and records it (``CurriculumState.apply``).
It sends nothing back: a slot's level reaches an actor when the slot is leased.

What the service trusts (the router's access control already lets only actors send
outcomes and slot requests, ``services/router/access_control.py``): a request or an
outcome message must come from the actor it names (its key), in the session of that
actor's live liveliness token, the first one if two processes use one id (the others'
requests are answered ``id_in_use``, and such an actor stops); without a live token a
request is answered ``no_token`` and leases nothing. Outcome numbers of a session only
grow: an outcome numbered at or below one already taken is a replay and is dropped. A
second curriculum service for a live run refuses to start.

Zenoh runs the handlers on its own threads; one lock guards the state. No message can stop
the service: decode errors are dropped and counted by reason, and any other
exception in a handler is logged and counted as ``handler_error``.
"""

from __future__ import annotations

import errno
import logging
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import zenoh
from prometheus_client.core import Metric
from prometheus_client.registry import Collector

from common import transport
from common.actor_sessions import ActorSessions
from common.atomic_file import save_json_atomic
from common.channels import (
    ASSIGN_REQUEST,
    ASSIGNMENTS,
    CONFIG,
    CURRICULUM_STATE,
    CURRICULUM_SUMMARY,
    OUTCOMES,
    Channel,
)
from common.credentials import Credentials
from common.keys import Keys, is_wildcard
from common.messages import Assignments, Outcomes, TaskCounters
from common.metrics import COUNTER, GAUGE, MetricSpec, family
from common.service import Service
from common.tasks import TRAIN_TASKS
from common.wire import DecodeError, decode, encode
from cts.config import RunConfig, config_differences
from cts.curriculum_state import CurriculumState, LeaseError

log = logging.getLogger(__name__)


# The state's metrics, computed from it at scrape time (``_StateCollector``), and the
# service's own counter
STATE_METRICS: dict[str, MetricSpec] = {
    m.name: m
    for m in (
        MetricSpec(
            "curriculum_level_mean", GAUGE, "Mean level over a terrain's slots", ("terrain",)
        ),
        MetricSpec("curriculum_slots", GAUGE, "Slots at each level", ("terrain", "level")),
        MetricSpec(
            "curriculum_success_rate",
            GAUGE,
            "Successes over the episodes received (whole run, persisted)",
            ("terrain",),
        ),
        MetricSpec(
            "curriculum_episodes",
            COUNTER,
            "Episodes applied to the curriculum by this process, by outcome",
            ("terrain", "outcome"),
        ),
        MetricSpec(
            "curriculum_outcomes_ignored",
            COUNTER,
            "Outcomes not recorded (slot unknown, not leased to the sender, another task or "
            "group than the slot's, a level move the rule cannot make) by this process, by "
            "reason",
            ("reason",),
        ),
        MetricSpec(
            "curriculum_level_resyncs",
            COUNTER,
            "Outcomes whose level was not the slot's recorded one: the actor's was taken",
        ),
        MetricSpec("curriculum_slots_leased", GAUGE, "Slots leased"),
        MetricSpec("curriculum_slots_free", GAUGE, "Slots in the pool"),
    )
}
WRITE_FAILURES = MetricSpec(
    "curriculum_state_write_failures",
    COUNTER,
    "State file writes that failed (kept in memory, tried again)",
    ("reason",),
)
CURRICULUM_METRICS: tuple[MetricSpec, ...] = (*STATE_METRICS.values(), WRITE_FAILURES)

SUMMARY_INTERVAL_S = 2.0  # a summary at least this often
SUMMARY_MIN_INTERVAL_S = 0.25  # and after changes, at most this often
SAVE_INTERVAL_S = 0.5  # the state file is rewritten at most this often
TICK_S = 0.05
CONFIG_BYTES = 1 << 20  # the largest config reply taken
# fields the learner may set on its own (``--iterations``): how long the run goes
LEARNERS_OWN = {"trainer.iterations"}


class CurriculumService(Service):
    def __init__(
        self,
        cfg: RunConfig,
        run_dir: Path,
        router: str,
        metrics_port: int | None = None,
        lease_grace_s: float = 10.0,
        credentials: Credentials | None = None,
    ) -> None:
        super().__init__(
            "curriculum", cfg.name, router, cfg.cluster.drop_log_s, credentials,
            cfg.cluster.max_message_bytes,
        )  # fmt: skip
        self.cfg = cfg
        self.run_dir = Path(run_dir)
        self.state_path = self.run_dir / cfg.cluster.curriculum_state
        port = cfg.cluster.metrics_port_curriculum if metrics_port is None else metrics_port
        self.metrics_port = port
        self.lease_grace_s = lease_grace_s
        self.max_bytes = cfg.cluster.max_message_bytes

        self._lock = threading.Lock()
        self._sessions = ActorSessions()  # which process speaks for each actor id
        self.state, self.restored = self._restore()
        # the Prometheus counters count this process's episodes (a restart resets them)
        self._base_episodes = self._episode_counts()
        self._base_ignored = dict(self.state.ignored)

        self._dirty = False  # state changed since the last save
        self._summary_due = True  # state changed since the last summary
        self._last_save = self._last_summary = -1e18
        self._grace_deadline: float | None = None
        self._ticker: threading.Thread | None = None
        self._stop_ticker = threading.Event()
        self._learner_seen = threading.Event()  # a learner appeared: compare configs
        self.refused: list[str] = []  # fields in which the learner's config differs
        self._make_metrics()

    # ------------------------------------------------------------------ setup
    def _make_metrics(self) -> None:
        """The state's metrics are computed from the state at scrape time (a collector), so
        a scrape always shows the current pool; the drop counter counts as drops happen."""
        self.registry.register(_StateCollector(self))
        self.write_failures = self.metrics([WRITE_FAILURES])[WRITE_FAILURES.name]
        self._write_error_logged = -1e18

    def _restore(self) -> tuple[CurriculumState, int]:
        """The saved state, else its previous good copy, else a fresh one (a corrupt file is
        moved aside; ``CurriculumState.restore``); logs what was restored."""
        state, said = CurriculumState.restore(self.state_path, self.cfg)
        log.info("curriculum state: %s", said)
        if state.run != self.cfg.name:
            path = self.state_path
            log.warning("state file %s belongs to run %r, not %r", path, state.run, self.cfg.name)
        return state, len(state.slots)

    def start(self) -> None:
        with self._lock:
            actors = len({slot.actor for slot in self.state.slots if slot.actor is not None})
        log.info(
            "curriculum service for run %r: router %s, state file %s, restored %d slots "
            "(leases of %d actors, kept for those that show up within %.0f s), metrics port %s",
            self.cfg.name, self.router, self.state_path, self.restored, actors,
            self.lease_grace_s, self.metrics_port or "off",
        )  # fmt: skip
        if self.restored:
            with self._lock:
                levels = self.state.level_counts_text()
            log.info("restored slots per level (0/1/...): %s", levels)
        s = self.open_session()
        k = self.keys
        self.ensure_alone(k.curricula_alive, "a curriculum service")
        self.serve_metrics(self.metrics_port)  # after: a refused second service binds nothing
        self.declare(
            s.declare_queryable(k.assign, self.guard("assign", self._on_assign)),
            s.declare_queryable(k.curriculum_state, self.guard("state", self._on_state)),
            s.declare_subscriber(k.outcomes, self.guard("outcomes", self._on_outcomes)),
            s.liveliness().declare_subscriber(
                k.actors_alive, self.guard("liveliness", self._on_alive), history=True
            ),
            s.liveliness().declare_subscriber(
                k.learners_alive, self.guard("liveliness", self._on_learner), history=True
            ),
        )  # fmt: skip
        self.announce(self.session_id)
        self._ticker = threading.Thread(target=self._tick_loop, name="curriculum-tick", daemon=True)
        self._ticker.start()

    def on_close(self) -> None:
        """Stop the ticker and save the state (the handlers are already withdrawn), unless
        the service never ran (it refused to start beside a live one)."""
        self._stop_ticker.set()
        if not self.announced or self.yielded:
            return
        if self._ticker is not None:
            self._ticker.join(timeout=5.0)
        with self._lock:
            data = self.state.to_dict()
            self._dirty = False
            n = len(self.state.slots)
        self._write(data)
        log.info("curriculum service closed; %d slots saved to %s", n, self.state_path)

    # ------------------------------------------------------------------ handlers
    def _decode(self, payload: bytes, channel: Channel) -> Any:
        header, arrays = decode(payload, channel, self.max_bytes)
        if arrays:
            raise DecodeError("arrays", f"unexpected arrays {sorted(arrays)}")
        return header

    def _on_assign(self, query: zenoh.Query) -> None:
        if query.payload is None:
            self.drops.drop("assign", "empty", "query without payload")
            query.reply_err(b"empty")
            return
        try:
            req = self._decode(query.payload.to_bytes(), ASSIGN_REQUEST)
        except DecodeError as err:
            self.drops.drop("assign", err.reason, err.detail)
            query.reply_err(err.reason.encode())
            return
        with self._lock:
            refused = self._sessions.refused(req.actor, req.session)
            if refused:
                self.drops.drop("assign", refused, f"{req.actor} session {req.session}")
                query.reply_err(refused.encode())
                return
            try:
                slots = self.state.lease(req.actor, req.num_slots)
            except LeaseError as err:
                self.drops.drop("assign", err.reason, str(err))
                query.reply_err(err.reason.encode())
                return
            self._changed()
        query.reply(query.key_expr, encode(ASSIGNMENTS, Assignments(actor=req.actor, slots=slots)))
        log.info("leased %d slots to %s: %s", len(slots), req.actor, _ranges(slots))

    def _on_state(self, query: zenoh.Query) -> None:
        with self._lock:
            msg = self.state.to_msg()
        query.reply(query.key_expr, encode(CURRICULUM_STATE, msg))

    def _on_outcomes(self, sample: zenoh.Sample) -> None:
        try:
            msg = self._decode(sample.payload.to_bytes(), OUTCOMES)
        except DecodeError as err:
            self.drops.drop("outcomes", err.reason, err.detail)
            return
        if is_wildcard(sample.key_expr):
            self.drops.drop("outcomes", "wildcard_key", str(sample.key_expr)[:200])
            return
        sender = Keys.last_segment(str(sample.key_expr))
        if sender != msg.actor:
            self.drops.drop("outcomes", "actor_mismatch", f"key {sender!r}, header {msg.actor!r}")
            return
        if not msg.outcomes:
            return
        with self._lock:
            refused = self._sessions.refused(msg.actor, msg.session)
            fresh = [] if refused else self._fresh(msg)
            if fresh and self.state.apply(msg.model_copy(update={"outcomes": fresh})):
                self._changed()
        detail = f"{msg.actor} session {msg.session}"
        if refused:
            self.drops.drop("outcomes", refused, detail)
            return
        for _ in range(len(msg.outcomes) - len(fresh)):  # each replayed outcome
            self.drops.drop("outcomes", "replay", detail)

    def _fresh(self, msg: Outcomes) -> list:
        """The outcomes numbered above every one this session sent before, in order (lock
        held); the rest are replays."""
        last = self._sessions.last(msg.actor, msg.session)
        fresh = []
        for o in msg.outcomes:
            if o.episode > last:
                fresh.append(o)
                last = o.episode
        self._sessions.took(msg.actor, msg.session, last)
        return fresh

    def _on_learner(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            self._learner_seen.set()

    def _check_learner_config(self) -> None:
        """On the ticker thread: compare the learner's config with ours; on a difference,
        log it and stop. Without an answer, ask again at the next tick."""
        got = transport.query(self.session, self.keys.config, None, 2.0)
        if got is None:
            return
        self._learner_seen.clear()
        try:
            reply, _ = decode(got, CONFIG, CONFIG_BYTES)
            theirs = RunConfig.model_validate(reply.config)
        except (DecodeError, ValueError) as err:
            self.drops.drop("config", "bad_config", repr(err)[:200])
            return
        diffs = [d for d in config_differences(self.cfg, theirs) if d not in LEARNERS_OWN]
        if diffs:
            self.refused = diffs
            log.error(
                "the learner's config differs from this service's in %s: refusing to run "
                "(start the curriculum service with the learner's config)", ", ".join(diffs)
            )  # fmt: skip
            self.request_stop()

    def _on_alive(self, sample: zenoh.Sample) -> None:
        if is_wildcard(sample.key_expr):
            self.drops.drop("liveliness", "wildcard_key", str(sample.key_expr)[:200])
            return
        actor, session = Keys.actor_token(str(sample.key_expr))
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                first = self._sessions.appeared(actor, session) == 1
                if first and self.state.confirm(actor):
                    n = len(self.state.leased_to(actor))
                    log.info("actor %s is alive: its %d restored slots stay leased", actor, n)
                return
            first, _ = self._sessions.went(actor, session)
            released = self.state.release(actor) if first else []
            if released:
                self._changed()
        if released:
            log.info("actor %s is gone: %d slots back to the pool", actor, len(released))

    # ------------------------------------------------------------------ periodic work
    def _changed(self) -> None:
        """Called with the lock held after the state changed."""
        self._dirty = True
        self._summary_due = True

    def _tick_loop(self) -> None:
        while not self._stop_ticker.wait(TICK_S):
            try:
                self._tick()
            except Exception as err:
                self.handler_failed("tick", err)

    def _tick(self) -> None:
        if self._learner_seen.is_set():
            self._check_learner_config()
        now = time.monotonic()
        # the grace period of restored leases starts once the router is reachable
        waiting = self._grace_deadline is None and bool(self.state.unconfirmed)  # racy read: ok
        connected = waiting and self._connected()
        summary_payload = None
        save_data = None
        with self._lock:
            st = self.state
            if not st.unconfirmed:
                self._grace_deadline = None
            elif self._grace_deadline is None and connected:
                self._grace_deadline = now + self.lease_grace_s  # counted once connected
            elif self._grace_deadline is not None and now >= self._grace_deadline:
                for actor, ids in st.release_unconfirmed().items():
                    log.info(
                        "actor %s did not come back: %d slots back to the pool", actor, len(ids)
                    )
                self._grace_deadline = None
                self._changed()
            if self._dirty and now - self._last_save >= SAVE_INTERVAL_S:
                save_data = st.to_dict()
                self._dirty = False
                self._last_save = now
            since = now - self._last_summary
            if since >= SUMMARY_INTERVAL_S or (
                self._summary_due and since >= SUMMARY_MIN_INTERVAL_S
            ):
                summary_payload = encode(CURRICULUM_SUMMARY, st.summary())
                self._summary_due = False
                self._last_summary = now
        if save_data is not None and not self._write(save_data):
            with self._lock:
                self._dirty = True  # try again at the next interval
        if summary_payload is not None and self.session is not None:
            self.session.put(self.keys.curriculum_summary, summary_payload)

    def _connected(self) -> bool:
        try:
            return self.session is not None and bool(self.session.info.routers_zid())
        except Exception:
            return False

    def _write(self, data: dict[str, Any]) -> bool:
        """Save the state; a failure (a full disk, whatever the exception) is counted and
        logged at most once per ``cluster.drop_log_s``, and the caller tries again later."""
        try:
            save_json_atomic(data, self.state_path)
            return True
        except OSError as err:
            reason = errno.errorcode.get(err.errno or 0, "write_error").lower()
            self.write_failures.labels(self.cfg.name, reason).inc()
            now = time.monotonic()
            if now - self._write_error_logged >= self.cfg.cluster.drop_log_s:
                self._write_error_logged = now
                log.error("cannot write the curriculum state (kept in memory, tried again "
                          "every %.1f s): %s", SAVE_INTERVAL_S, err)  # fmt: skip
            return False

    def _episode_counts(self) -> dict[tuple[str, str], int]:
        """(terrain, outcome) -> episodes, every configured terrain included (lock held)."""
        out = {}
        for t in self.state.task_ids():
            c = self.state.counters.get(t, TaskCounters())
            name = TRAIN_TASKS[t]
            out[(name, "success")] = c.successes
            out[(name, "failure")] = c.failures
            out[(name, "neither")] = c.episodes - c.successes - c.failures
        return out


class _StateCollector(Collector):
    """``curriculum_level_mean``, ``curriculum_slots``, ``curriculum_success_rate``,
    ``curriculum_episodes_total``, ``curriculum_outcomes_ignored_total``,
    ``curriculum_level_resyncs_total``, ``curriculum_slots_leased`` and
    ``curriculum_slots_free``, read from the state."""

    def __init__(self, service: CurriculumService) -> None:
        self.svc = service

    def collect(self) -> Iterator[Metric]:
        svc, run = self.svc, self.svc.cfg.name
        with svc._lock:
            summary = svc.state.summary()
            episodes = svc._episode_counts()
            ignored = dict(svc.state.ignored)
            resyncs = svc.state.resyncs
        f = {name: family(spec) for name, spec in STATE_METRICS.items()}
        for terrain, m in summary.mean_level.items():
            f["curriculum_level_mean"].add_metric([run, terrain], m)
            f["curriculum_success_rate"].add_metric([run, terrain], summary.success_rate[terrain])
            for level, n in enumerate(summary.level_counts[terrain]):
                f["curriculum_slots"].add_metric([run, terrain, str(level)], n)
        for key, n in sorted(episodes.items()):
            f["curriculum_episodes"].add_metric([run, *key], n - svc._base_episodes.get(key, 0))
        for reason, n in sorted(ignored.items()):
            f["curriculum_outcomes_ignored"].add_metric(
                [run, reason], n - svc._base_ignored.get(reason, 0)
            )
        f["curriculum_level_resyncs"].add_metric([run], resyncs)
        f["curriculum_slots_leased"].add_metric([run], summary.leased_slots)
        f["curriculum_slots_free"].add_metric([run], summary.free_slots)
        yield from f.values()


def _ranges(slots: list[Any]) -> str:
    """Slot ids as compact ranges: "0-7, 12"."""
    ids = sorted(s.slot for s in slots)
    runs: list[list[int]] = []
    for i in ids:
        if runs and i == runs[-1][1] + 1:
            runs[-1][1] = i
        else:
            runs.append([i, i])
    return ", ".join(f"{a}-{b}" if b > a else f"{a}" for a, b in runs)
