"""Actor service: a batched Go1 env stepped with the latest policy, rollouts out over Zenoh.

Stateless: at start it asks the learner for the run's config and the latest weights and the
curriculum service for env slots; nothing about an actor is configured anywhere else.

- Each env of the actor runs one global slot's assignment (task, level, group). As an
  episode ends, before the env resets, the actor draws the slot's next level by the
  curriculum rule (``curriculum_step.advance_levels``), so a new level applies to the very
  next episode.
- Rollout chunks of T steps are published on ``rollout/<actor>``, tagged with the actor id
  and the oldest weights version used in the chunk.
- New weights are swapped in as soon as they arrive, between two env steps.
- Finished episodes go to the curriculum (``outcomes/<actor>``) after each chunk, with
  their global slot and the level drawn for the next episode; the service checks and
  records them. While the curriculum service is down (its liveliness token gone) the actor
  goes on drawing levels and drops the outcomes, counting them. When the service comes
  back the actor asks for its slots again; for the slots it keeps, its own levels stand
  (the service takes them from the next outcomes).
- Trust: the actor takes weights only from a learner session whose liveliness token it
  has seen, never an older version of the same session (a new session, a learner restart,
  may go back to its checkpoint's version). Its chunks and outcomes carry its own session
  id, chunk and episode numbers, which the learner and the curriculum service check
  against its token. An actor id already used by a live actor is refused by the curriculum
  service (``id_in_use``), and the actor stops.
- SIGTERM/SIGINT: the chunk in progress is dropped (the learner only takes whole T-step
  chunks), the liveliness token is withdrawn and the session closed.
"""

from __future__ import annotations

import logging
import math
import threading
import time
import zlib

import numpy as np
import torch
import zenoh

from common.channels import ASSIGN_REQUEST, ASSIGNMENTS, CONFIG, OUTCOMES, ROLLOUT, WEIGHTS
from common.credentials import Credentials
from common.keys import Keys
from common.messages import (
    AssignRequest,
    Outcome,
    Outcomes,
    RolloutHeader,
    SlotAssignment,
    WeightsHeader,
)
from common.metrics import COUNTER, GAUGE, MetricSpec
from common.service import AlreadyRunningError, Service
from common.tasks import TRAIN_TASKS
from common.transport import RELIABLE, query, query_reply, wait_for
from common.wire import DecodeError, decode, encode
from cts.config import RunConfig
from cts.modules.cts_policy import CTSPolicy
from cts.runners.collector import RolloutCollector, RolloutInfo
from cts.storage.rollout import RolloutBatch
from services.actor.assignments import fixed_assignments
from services.actor.pacing import ChunkWindow, pacing_ahead
from sim.curriculum_step import advance_levels, hand_over
from sim.env import EpisodeOutcome, Go1VecEnv
from sim.terminations import END_CAUSES

log = logging.getLogger("actor")
MAX_CONFIG_BYTES = 1 << 20
MAX_WAIT_S = 10.0  # longest wait for new weights before collecting on the current ones
SLOW_WEIGHTS_S = 1.0  # published weights older than this when swapped in are logged
SLOT_TRIES = 3  # a lease refused as ``no_token`` (the token not seen yet) is asked again
# a lease refused as ``id_in_use`` is asked again for this long before the actor stops: the
# token of a process of the same id that died without closing its link lasts Zenoh's lease
# (10 s)
ID_IN_USE_WAIT_S = 15.0


class ActorStopped(Exception):  # noqa: N818 (a signal, not an error)
    """Raised between env steps to end the actor's loop."""


OUTCOME_LABELS = ("success", "failure", "neither")  # an episode's outcome, as a label


ACTOR_METRICS: tuple[MetricSpec, ...] = (
    MetricSpec("actor_env_steps_per_second", GAUGE, "Env-steps/s of the last chunk", ("actor",)),
    MetricSpec("actor_env_steps", COUNTER, "Env-steps simulated", ("actor",)),
    MetricSpec("actor_rollouts_published", COUNTER, "Rollout chunks published", ("actor",)),
    MetricSpec("actor_rollout_bytes", COUNTER, "Bytes of rollout chunks published", ("actor",)),
    MetricSpec("actor_publish_seconds", COUNTER, "Time spent encoding and publishing", ("actor",)),
    MetricSpec("actor_policy_version", GAUGE, "Weights version in use", ("actor",)),
    MetricSpec("actor_weight_swaps", COUNTER, "Weights swapped in", ("actor",)),
    MetricSpec(
        "actor_weights_delay_seconds",
        GAUGE,
        "From the learner publishing weights to their first use here (last swap)",
        ("actor",),
    ),
    MetricSpec(
        "actor_curriculum_connected",
        GAUGE,
        "1 while the curriculum service is reachable",
        ("actor",),
    ),
    MetricSpec(
        "actor_curriculum_level_mean",
        GAUGE,
        "Mean level of this actor's envs",
        ("actor", "terrain"),
    ),
    MetricSpec("actor_episodes", COUNTER, "Finished episodes", ("actor", "terrain", "outcome")),
    MetricSpec(
        "actor_episode_ends",
        COUNTER,
        "Finished episodes by what ended them (" + ", ".join(END_CAUSES) + ")",
        ("actor", "terrain", "cause"),
    ),
    MetricSpec(
        "actor_leg_contact_episodes",
        COUNTER,
        "Finished episodes in which a hip or thigh touched something, by outcome",
        ("actor", "terrain", "outcome"),
    ),
    MetricSpec(
        "actor_tracking_reward_fraction",
        GAUGE,
        "Tracking return over its maximum (velocity, or waypoint on point-tracking tasks), "
        "over the episodes that ended in the last chunk",
        ("actor", "terrain"),
    ),
)


class ActorMetrics:
    """The actor's metrics (``ACTOR_METRICS``), by role."""

    def __init__(self, svc: Service, run: str, actor: str) -> None:
        m = svc.metrics(ACTOR_METRICS)
        self.rate = m["actor_env_steps_per_second"]
        self.steps = m["actor_env_steps"]
        self.published = m["actor_rollouts_published"]
        self.bytes = m["actor_rollout_bytes"]
        self.publish_s = m["actor_publish_seconds"]
        self.version = m["actor_policy_version"]
        self.swaps = m["actor_weight_swaps"]
        self.weights_delay = m["actor_weights_delay_seconds"]
        self.curriculum_up = m["actor_curriculum_connected"]
        self.level = m["actor_curriculum_level_mean"]
        self.episodes = m["actor_episodes"]
        self.ends = m["actor_episode_ends"]
        self.leg_contact = m["actor_leg_contact_episodes"]
        self.tracking = m["actor_tracking_reward_fraction"]
        self.labels = (run, actor)
        # Every task's outcome series exist from the start at 0, so that a ratio of rates
        # (successes with a leg contact over successes) reads 0 or "no successes yet" from
        # the data, never a missing series
        for task in TRAIN_TASKS:
            for outcome in OUTCOME_LABELS:
                self.episodes.labels(run, actor, task, outcome)
                self.leg_contact.labels(run, actor, task, outcome)
            for cause in END_CAUSES:
                self.ends.labels(run, actor, task, cause)


def decode_weights(
    payload: bytes, shapes: dict[str, tuple[torch.dtype, tuple[int, ...]]], max_bytes: int
) -> tuple[WeightsHeader, dict[str, torch.Tensor]]:
    """A weights message as a state dict whose names, dtypes and shapes are ``shapes``'
    and whose floats are finite; raises ``DecodeError`` naming the reason.

    Runs on Zenoh's threads, so its checks use numpy only: a torch op on a second thread
    gives that thread an OpenMP team of its own, and more OpenMP threads than cores slow
    every later torch op on the main thread (``benchmarks/bench_thread_teams.py``)."""
    header, arrays = decode(payload, WEIGHTS, max_bytes)
    if arrays.keys() != shapes.keys():
        raise DecodeError("weights_mismatch", "parameter names differ from the config's")
    state = {}
    for name, a in arrays.items():
        dtype, shape = shapes[name]
        t = torch.from_numpy(np.array(a))
        if t.dtype != dtype or tuple(t.shape) != shape:
            raise DecodeError("weights_mismatch", f"{name}: {t.dtype} {tuple(t.shape)}")
        if a.dtype.kind == "f" and not np.isfinite(a).all():
            raise DecodeError("non_finite", name)
        state[name] = t
    return header, state


class ActorService(Service):
    def __init__(
        self,
        actor: str,
        run: str,
        router: str,
        metrics_port: int = 0,
        start_timeout_s: float = 120,
        credentials: Credentials | None = None,
    ) -> None:
        super().__init__("actor", run, router, credentials=credentials)
        Keys(run).rollout(actor)  # a ValueError naming a bad id, before anything starts
        self.actor = actor
        self.metrics = ActorMetrics(self, run, actor)
        self.metrics_port = metrics_port
        self.start_timeout_s = start_timeout_s
        self._lock = threading.Lock()
        # (version, state, header, how they came: published or queried), until swapped in
        self._pending_weights: tuple[int, dict[str, torch.Tensor], WeightsHeader, str] | None = None
        self._late_weights = 0  # swaps of weights older than SLOW_WEIGHTS_S since the last note
        self._late_logged_at = -math.inf
        self._outbox: list[Outcome] = []  # outcomes of this chunk, sent after it
        self._curricula: set[str] = set()  # live curriculum service sessions
        self._learners: set[str] = set()  # live learner sessions
        self._learner_session: str | None = None  # of the weights in use or pending
        self._accepted_version = -1  # newest version taken from that session
        self._need_slots = True
        self._need_weights = False
        self._new_weights = threading.Event()
        self.version = -1
        self.chunk = 0
        self.episodes = 0  # outcomes numbered so far (this session)

    # ------------------------------------------------------------------ start
    def start(self) -> None:
        s = self.open_session()
        k = self.keys
        self.cfg = self._fetch_config()
        cfg = self.cfg
        self.drops.interval = cfg.cluster.drop_log_s
        self.window = ChunkWindow(pacing_ahead(cfg.cluster))
        self.policy = CTSPolicy(cfg.policy, cfg.env).eval()
        self._shapes = {n: (t.dtype, tuple(t.shape)) for n, t in self.policy.state_dict().items()}
        self.declare(
            s.declare_subscriber(k.weights, self.guard("weights", self._on_weights)),
            s.liveliness().declare_subscriber(
                k.curricula_alive, self.guard("liveliness", self._on_curriculum), history=True
            ),
            s.liveliness().declare_subscriber(
                k.learners_alive, self.guard("liveliness", self._on_learner)
            ),
        )  # fmt: skip
        for reply in s.liveliness().get(k.learners_alive, timeout=2.0):
            if reply.ok is not None:
                self._learners.add(Keys.last_segment(str(reply.ok.key_expr)))
        self.announce(self.actor, self.session_id)
        self._first_weights()
        seed = cfg.seed + zlib.crc32(self.actor.encode())
        self.env = Go1VecEnv(cfg.env, seed=seed)
        self.level_rng = np.random.default_rng([seed % 2**32, 1])
        self.env.on_episode_end = self._episodes_ended
        n = self.env.num_envs
        # until the curriculum answers: the trainer's default assignments, no global slots
        self.env.assign(np.arange(n), *fixed_assignments(cfg, self.env.rng))
        self.slot = np.full(n, -1)  # global slot of each env's current episode
        self.pending_slot = np.full(n, -1)  # ... and of its next one
        self._request_slots(timeout_s=5.0)
        self.collector = RolloutCollector(self.env, self.policy, cfg.trainer.steps_per_env, "cpu")
        self.slot[:] = self.pending_slot  # the collector's reset applied the assignments
        self._pub_rollout = s.declare_publisher(k.rollout(self.actor), **RELIABLE)
        self.declare(self._pub_rollout)
        self.serve_metrics(self.metrics_port)
        log.info(
            "actor %s: %d envs, run %s, weights v%d, %s",
            self.actor,
            n,
            cfg.name,
            self.version,
            "slots leased" if not self._need_slots else "no curriculum yet: default assignments",
        )

    def _first_weights(self) -> None:
        """Ask for the latest weights until a learner whose token is live answers with
        weights that fit the config (``start_timeout_s`` at most)."""
        k, end = self.keys, time.monotonic() + self.start_timeout_s
        while self.version < 0:
            if self.stopping.is_set():
                raise ConnectionError("stopped while waiting for the learner's weights")
            got = wait_for(self.session, k.weights_latest, None, max(0.1, end - time.monotonic()))
            if got is not None:
                self._take_weights(got, "queried")
                self._swap_weights()
            if self.version < 0 and time.monotonic() >= end:
                raise RuntimeError(
                    f"no weights that fit the run's config from a live learner within "
                    f"{self.start_timeout_s} s (see the drops above)"
                )
            if self.version < 0:
                time.sleep(0.5)

    def _fetch_config(self) -> RunConfig:
        got = wait_for(self.session, self.keys.config, None, self.start_timeout_s)
        if got is None:
            raise RuntimeError(f"no config from the learner within {self.start_timeout_s} s")
        reply, _ = decode(got, CONFIG, MAX_CONFIG_BYTES)
        return RunConfig.model_validate(reply.config)

    # ------------------------------------------------------------------ callbacks (zenoh threads)
    # No torch ops here, numpy only (see ``decode_weights``).
    def _on_weights(self, sample: zenoh.Sample) -> None:
        self._take_weights(sample.payload.to_bytes(), "published")

    def _take_weights(self, payload: bytes, route: str) -> None:
        try:
            limit = self.cfg.cluster.max_message_bytes
            header, state = decode_weights(payload, self._shapes, limit)
        except DecodeError as err:
            self.drops.drop("weights", err.reason, err.detail)
            return
        with self._lock:  # set under the lock: set exactly while weights are pending
            reason = self._weights_refused(header)
            if reason is None:
                self._learner_session = header.learner_session
                self._accepted_version = header.version
                self._pending_weights = (header.version, state, header, route)
                self._new_weights.set()
        if reason is not None:
            detail = f"v{header.version} of learner session {header.learner_session}"
            self.drops.drop("weights", reason, detail)

    def _weights_refused(self, header: WeightsHeader) -> str | None:
        """Why weights are not taken (lock held): their learner session has no live token
        (``unknown_learner``), or they are older than what that session already gave
        (``old_version``). Another live session is a learner restart: any version."""
        if header.learner_session not in self._learners:
            return "unknown_learner"
        same = header.learner_session == self._learner_session
        if same and header.version < self._accepted_version:
            return "old_version"
        return None

    def _on_learner(self, sample: zenoh.Sample) -> None:
        """A (re)started learner: ask for its weights after this chunk, whatever their
        version (it may have resumed from a checkpoint behind ours)."""
        session = Keys.last_segment(str(sample.key_expr))
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._learners.add(session)
                self._need_weights = True
            else:
                self._learners.discard(session)

    def _on_curriculum(self, sample: zenoh.Sample) -> None:
        session = Keys.last_segment(str(sample.key_expr))
        with self._lock:
            was_alive = bool(self._curricula)
            if sample.kind == zenoh.SampleKind.PUT:
                self._curricula.add(session)
            else:
                self._curricula.discard(session)
            alive = bool(self._curricula)
            if alive and not was_alive:
                self._need_slots = True  # a (re)started service: ask for our slots again
        if alive == was_alive:
            return
        log.info(
            "curriculum service %s",
            "up" if alive else "down: keeping slots and levels, dropping outcomes until it is back",
        )

    # ------------------------------------------------------------------ between steps
    def _between_steps(self) -> None:
        if self.stopping.is_set():
            raise ActorStopped
        self._swap_weights()

    def _swap_weights(self) -> None:
        with self._lock:
            pending, self._pending_weights = self._pending_weights, None
            self._new_weights.clear()
        if pending is None:
            return
        version, state, header, route = pending
        published_at = header.published_at
        self.policy.load_state_dict(state)
        # only published weights have a delay: queried ones are the learner's latest, made
        # when it last published (up to REPUBLISH_S ago while it waits for a batch)
        if published_at > 0 and route == "published":
            delay = time.time() - published_at
            self.metrics.weights_delay.labels(*self.metrics.labels).set(delay)
            if delay > SLOW_WEIGHTS_S:
                self._note_late_weights(version, delay)
        self.version = version
        self.window.on_weights(header.chunks_per_actor, header.chunks_done.get(self.actor))
        self.metrics.version.labels(*self.metrics.labels).set(version)
        self.metrics.swaps.labels(*self.metrics.labels).inc()

    def _note_late_weights(self, version: int, delay: float) -> None:
        """Log weights used ``delay`` s after the learner published them, at most once per
        ``cluster.drop_log_s`` (a remote actor's skewed clock would make every swap late)."""
        self._late_weights += 1
        now = time.monotonic()
        if now - self._late_logged_at < self.drops.interval:
            return
        log.info(
            "weights v%d in use %.2f s after the learner published them; %d late swaps "
            "since the last note", version, delay, self._late_weights,
        )  # fmt: skip
        self._late_logged_at, self._late_weights = now, 0

    # ------------------------------------------------------------------ curriculum
    def _request_slots(self, timeout_s: float) -> None:
        """Lease one global slot per env; on success the slots apply at each env's next
        reset (with the levels of ``_keep_our_levels``). Without an answer the actor keeps
        what it runs. Raises ``AlreadyRunningError`` when the service says a live actor
        already uses this id."""
        got, err = self._ask_for_slots(timeout_s)
        if err is not None:
            self.drops.drop("assignments", "refused", err.decode(errors="replace")[:100])
        if got is None:
            self.metrics.curriculum_up.labels(*self.metrics.labels).set(0)
            return
        try:
            leased = self._decode_slots(got)
        except DecodeError as err:
            self.drops.drop("assignments", err.reason, err.detail)
            return
        slots = self._keep_our_levels(leased)
        self._assign(np.arange(self.env.num_envs), slots)
        log.info(
            "actor %s: leased slots (slot:level) %s",
            self.actor,
            " ".join(f"{a.slot}:{a.level}" for a in slots),
        )
        with self._lock:
            self._need_slots = False
        self.metrics.curriculum_up.labels(*self.metrics.labels).set(1)

    def _ask_for_slots(self, timeout_s: float) -> tuple[bytes | None, bytes | None]:
        """The curriculum service's answer to our request: (reply, error reply). Asks again
        while our token has not reached the service (``no_token``, ``SLOT_TRIES`` times)
        and while the id is in use (a process of this id that just died); raises
        ``AlreadyRunningError`` once it has been in use for ``ID_IN_USE_WAIT_S``."""
        req = AssignRequest(actor=self.actor, session=self.session_id, num_slots=self.env.num_envs)
        payload = encode(ASSIGN_REQUEST, req)
        attempt, in_use_since = 0, None
        while True:
            got, err = query_reply(self.session, self.keys.assign, payload, timeout_s)
            attempt += 1
            if err == b"id_in_use" and not self.stopping.is_set():
                in_use_since = in_use_since or time.monotonic()
                if time.monotonic() - in_use_since > ID_IN_USE_WAIT_S:
                    raise AlreadyRunningError(
                        f"actor id {self.actor!r} is already used by a live actor of run "
                        f"{self.run!r} (for more than {ID_IN_USE_WAIT_S:.0f} s, so not a "
                        "process of that id that just died): start this one with another --id"
                    )
                time.sleep(1.0)
                continue
            if err != b"no_token" or attempt >= SLOT_TRIES:
                return got, err
            time.sleep(0.5)  # our token has not reached the service yet

    def _decode_slots(self, payload: bytes) -> list[SlotAssignment]:
        """The slots of an assignments reply, one per env; raises ``DecodeError``."""
        msg, _ = decode(payload, ASSIGNMENTS, self.cfg.cluster.max_message_bytes)
        if len(msg.slots) != self.env.num_envs:
            raise DecodeError("assignments", f"{len(msg.slots)} slots for {self.env.num_envs} envs")
        return msg.slots

    def _keep_our_levels(self, leased: list[SlotAssignment]) -> list[SlotAssignment]:
        """``leased`` with the level this actor drew for each slot it already runs, whichever
        env gets it: the actor's is newer than a restarted service's."""
        _, level, _ = self.env.next_assignment()
        ours = {int(s): int(level[e]) for e, s in enumerate(self.pending_slot) if s >= 0}
        return [
            a.model_copy(update={"level": ours[a.slot]}) if a.slot in ours else a for a in leased
        ]

    def _assign(self, envs: np.ndarray, slots: list[SlotAssignment]) -> None:
        self.env.assign(
            envs,
            np.array([a.task for a in slots]),
            np.array([a.level for a in slots]),
            np.array([a.group for a in slots], np.int8),
        )
        self.pending_slot[envs] = [a.slot for a in slots]

    def _episodes_ended(self, outcomes: list[EpisodeOutcome]) -> None:
        """``Go1VecEnv.on_episode_end``: before the envs reset, draw their next levels (not
        where a newly leased slot is pending) and queue the outcomes; count them."""
        m, (run, actor) = self.metrics, self.metrics.labels
        for o in outcomes:
            name = TRAIN_TASKS[o.task] if o.task < len(TRAIN_TASKS) else str(o.task)
            kind = OUTCOME_LABELS[0 if o.success else 1 if o.failure else 2]
            m.episodes.labels(run, actor, name, kind).inc()
            m.ends.labels(run, actor, name, o.ended_by).inc()
            if o.leg_contact:
                m.leg_contact.labels(run, actor, name, kind).inc()
        keep = self.pending_slot != self.slot
        records = advance_levels(self.env, outcomes, self.slot, self.level_rng, keep, self.episodes)
        self.episodes += len(records)
        hand_over(self.env, records, self.slot, self.pending_slot)
        self._outbox += records
        for o in outcomes:
            self.slot[o.slot] = self.pending_slot[o.slot]  # its next episode starts now

    def _report(self, outcomes: list[EpisodeOutcome]) -> None:
        """After a chunk: the tracking gauges of its episodes, and its outcomes to the
        curriculum (dropped and counted while the service is down)."""
        run, actor = self.metrics.labels
        tracking: dict[str, list[float]] = {}
        for o in outcomes:
            frac = self.env.rewards.tracking_fraction(o.task, o.returns, o.length)
            if frac == frac and o.task < len(TRAIN_TASKS):
                tracking.setdefault(TRAIN_TASKS[o.task], []).append(frac)
        for name, fracs in tracking.items():
            self.metrics.tracking.labels(run, actor, name).set(float(np.mean(fracs)))
        records, self._outbox = self._outbox, []
        if not records:
            return
        with self._lock:
            alive = bool(self._curricula)
        if not alive:
            for _ in records:
                self.drops.drop("outcomes", "curriculum_down", "service unreachable")
            return
        self.session.put(
            self.keys.outcome(self.actor),
            encode(OUTCOMES, Outcomes(actor=self.actor, session=self.session_id, outcomes=records)),
        )

    # ------------------------------------------------------------------ loop
    def _wait_for_weights(self) -> None:
        """With a full window of chunks in flight (``pacing``), wait for the next weights
        (at most ``MAX_WAIT_S``: without a learner the actor carries on)."""
        end = time.monotonic() + MAX_WAIT_S
        while not self.window.may_send() and not self.stopping.is_set():
            if time.monotonic() >= end:
                return
            if self._new_weights.wait(0.2):
                self._swap_weights()

    def run_one_chunk(self) -> None:
        self._wait_for_weights()
        self._swap_weights()  # what arrived since the last chunk
        # the chunk is tagged with its first step's version: the oldest when versions rise,
        # and after a learner restart (versions fall) one the learner drops as too new
        self._chunk_version = self.version
        batch, info = self.collector.collect(self._between_steps)
        t0 = time.perf_counter()
        episodes = info.summaries()
        header = RolloutHeader(
            actor=self.actor,
            session=self.session_id,
            chunk=self.chunk,
            policy_version=self._chunk_version,
            num_steps=batch.num_steps,
            num_envs=batch.num_envs,
            num_students=int(batch.student_ids.numel()),
            seconds=info.seconds,
            episodes=episodes,
        )
        arrays = {f: getattr(batch, f).numpy() for f in batch.__dataclass_fields__}
        payload = encode(ROLLOUT, header, arrays)
        limit = self.cfg.cluster.max_message_bytes
        if len(payload) <= limit:
            self._publish(payload, batch, info, time.perf_counter() - t0)
        else:  # Zenoh would drop it on the way, without a word
            self.drops.drop("rollout", "too_large", f"a chunk of {len(payload)} bytes > "
                            f"cluster.max_message_bytes {limit}: run fewer envs per actor or "
                            "raise the limit (and the router's --max-message-bytes)")  # fmt: skip
        self._report(info.outcomes)
        with self._lock:
            need = self._need_slots and bool(self._curricula)
            need_weights, self._need_weights = self._need_weights, False
        if need:
            self._request_slots(timeout_s=2.0)
        if need_weights and (got := query(self.session, self.keys.weights_latest, None, 2.0)):
            self._take_weights(got, "queried")
        self._export_levels()

    def _publish(
        self, payload: bytes, batch: RolloutBatch, info: RolloutInfo, encode_s: float
    ) -> None:
        t0 = time.perf_counter()
        self._pub_rollout.put(payload)
        m, lab = self.metrics, self.metrics.labels
        m.publish_s.labels(*lab).inc(encode_s + time.perf_counter() - t0)
        m.published.labels(*lab).inc()
        m.bytes.labels(*lab).inc(len(payload))
        m.steps.labels(*lab).inc(batch.num_steps * batch.num_envs)
        m.rate.labels(*lab).set(batch.num_steps * batch.num_envs / max(info.seconds, 1e-9))
        self.window.sent(self.chunk)
        self.chunk += 1

    def _export_levels(self) -> None:
        run, actor = self.metrics.labels
        for k, name in enumerate(TRAIN_TASKS):
            sel = self.env.task == k
            if sel.any():
                self.metrics.level.labels(run, actor, name).set(float(self.env.level[sel].mean()))

    def serve(self) -> None:
        """Chunks until SIGTERM/SIGINT; the chunk in progress then is dropped."""
        try:
            while not self.stopping.is_set():
                self.run_one_chunk()
        except ActorStopped:
            log.info("actor %s stopping: dropped the chunk in progress", self.actor)

    def on_close(self) -> None:
        log.info("actor %s stopped after %d chunks", self.actor, self.chunk)
