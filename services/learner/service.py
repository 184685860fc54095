"""Learner service: rollouts in over Zenoh, CTS-MoE updates, versioned weights out.

Message flow (the channels of ``common/channels.py``):
- serves the run's config (``config``) and the latest weights (``weights/latest``);
- subscribes to rollout chunks (``rollout/*``): each is decoded on arrival and checked
  against the config (shapes, dtypes, finite values) and its policy lag, and its task ids
  and student columns are checked when the learner takes it; bad or stale chunks are
  dropped and counted by reason, and so are chunks arriving while
  ``(max_policy_lag + 2)`` batches already wait (they would go stale in the queue);
- once the queued chunks hold ``cluster.learner_batch_env_steps`` env-steps it assembles
  them into one ``RolloutBatch`` (chunks side by side along the env axis), runs
  ``CTSPPO.update`` and publishes the new weights (``weights``, version = iteration) and a
  ``Progress`` summary (``progress``);
- checkpoints every ``trainer.save_interval`` iterations and on exit, and resumes from the
  newest checkpoint on start: the iteration (and so the weights version) continues. The
  checkpoint also keeps the highest curriculum level any slot has held per terrain, from
  the curriculum summaries (``curriculum_summary``), for the evaluation's level table;
- writes each iteration's scalars to TensorBoard (``run_dir/tensorboard``), the same ones
  the in-process trainer writes, and stops once ``trainer.iterations`` are done, saying
  that the run is complete (``--iterations`` goes on).

A chunk made by weights newer than the learner's (published before a restart, lost since)
is dropped as ``future_version``; actors take whatever version the learner publishes.

What the learner trusts (the router's access control already lets only actors put
rollouts, ``services/router/access_control.py``): a chunk's actor id must be its key's, and
its session that of the actor's live liveliness token (the first one, if two processes use
one id: ``id_in_use``); a chunk number a session already sent is a ``duplicate``. The
queue is bounded in env-steps and in bytes (``queue_full``). A batch whose update leaves
any statistic or weight non-finite is undone and skipped (``bad_batch``); a checkpoint
that cannot be written (disk full, non-finite state) is logged and counted, and training
goes on. A second learner for a live run refuses to start.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from pathlib import Path

import numpy as np
import torch
import zenoh
from torch.utils.tensorboard import SummaryWriter

from common.atomic_file import WriteError
from common.channels import CONFIG, CURRICULUM_SUMMARY, PROGRESS, ROLLOUT, WEIGHTS
from common.credentials import Credentials
from common.keys import Keys, is_wildcard
from common.messages import ConfigReply, Progress, WeightsHeader
from common.metrics import COUNTER, GAUGE, HISTOGRAM, MetricSpec
from common.service import Service
from common.tasks import NUM_LEVELS, TRAIN_TASKS
from common.wire import DecodeError, check_arrays, decode, encode
from cts.algorithms.cts_ppo import CTSPPO, BadBatchError, UpdateStats
from cts.config import RunConfig
from cts.runners.report import (
    REPORT_METRICS,
    PrometheusReport,
    iteration_scalars,
    level_scalars,
    reward_per_task,
    write_tensorboard,
)
from cts.storage.checkpoint import (
    NonFiniteStateError,
    learner_state,
    load_checkpoint,
    restore_newest,
    save_checkpoint,
)
from cts.storage.rollout import (
    BatchError,
    RolloutBatch,
    concat_envs,
    rollout_dims,
    rollout_specs,
)
from services.learner.inbox import Chunk, RolloutInbox

log = logging.getLogger("learner")
REPUBLISH_S = 5.0  # while waiting for a batch, the current weights go out again this often
TENSORBOARD_FLUSH_S = 10.0


def weights_message(
    policy: torch.nn.Module,
    learner_session: str,
    version: int,
    chunks_per_actor: int = 0,
    chunks_done: dict[str, int] | None = None,
) -> bytes:
    """The policy's state dict as a weights message (float and int arrays, no pickle), with
    the pacing figures for the actors (``services/actor/pacing.py``)."""
    arrays = {k: v.detach().cpu().numpy() for k, v in policy.state_dict().items()}
    header = WeightsHeader(
        version=version,
        learner_session=learner_session,
        published_at=time.time(),
        chunks_per_actor=chunks_per_actor,
        chunks_done=dict(chunks_done or {}),
    )
    return encode(WEIGHTS, header, arrays)


def decode_chunk(payload: bytes, cfg: RunConfig) -> Chunk:
    """Decode a rollout chunk and check its schema, size, dtypes, shapes and finite values;
    raises ``DecodeError`` naming the reason.

    Runs on Zenoh's threads, so it uses numpy only: a torch op on a second thread gives
    that thread an OpenMP team of its own, and with more OpenMP threads than cores every
    later update on the main thread runs about 1.5x slower (``bench_thread_teams.py``)."""
    header, arrays = decode(payload, ROLLOUT, cfg.cluster.max_message_bytes)
    if header.num_steps != cfg.trainer.steps_per_env:
        raise DecodeError(
            "shape", f"chunk of {header.num_steps} steps, expected {cfg.trainer.steps_per_env}"
        )
    dims = rollout_dims(header.num_steps, header.num_envs, header.num_students)
    check_arrays(arrays, rollout_specs(cfg), dims)
    return Chunk(header, arrays, len(payload))


def chunk_batch(chunk: Chunk, cfg: RunConfig) -> RolloutBatch:
    """The chunk's arrays as a checked ``RolloutBatch`` (task ids, student columns), on the
    learner's own thread; raises ``DecodeError`` naming the reason."""
    batch = RolloutBatch(**{k: torch.from_numpy(np.array(v)) for k, v in chunk.arrays.items()})
    try:
        batch.validate(cfg)
    except BatchError as err:
        raise DecodeError(err.reason, str(err)) from None
    return batch


LEARNER_METRICS: tuple[MetricSpec, ...] = (
    MetricSpec("learner_iteration", GAUGE, "Learner iteration"),
    MetricSpec("learner_policy_lag_versions", HISTOGRAM, "Policy lag of used chunks"),
    MetricSpec("learner_rollouts_received", COUNTER, "Rollout chunks accepted", ("actor",)),
    # per actor, from the chunks themselves: actors on other machines, which no Prometheus
    # scrapes, show up here too
    MetricSpec(
        "learner_actor_env_steps",
        COUNTER,
        "Env-steps in the chunks used from each actor",
        ("actor",),
    ),
    MetricSpec(
        "learner_actor_collect_seconds",
        COUNTER,
        "Actor wall time spent on the chunks used from it, s",
        ("actor",),
    ),
    MetricSpec("learner_env_steps", COUNTER, "Env-steps used in updates"),
    MetricSpec(
        "learner_bad_batches", COUNTER, "Batches skipped: their update left a non-finite state"
    ),
    MetricSpec(
        "learner_checkpoint_failures", COUNTER, "Checkpoints not written, by reason", ("reason",)
    ),
    *REPORT_METRICS,  # an iteration's figures (``cts.runners.report``)
)


class LearnerMetrics:
    """The learner's metrics (``LEARNER_METRICS``), by role."""

    def __init__(self, svc: Service, max_lag: int) -> None:
        m = svc.metrics(LEARNER_METRICS, {"learner_policy_lag_versions": list(range(max_lag + 2))})
        self.iteration = m["learner_iteration"]
        self.lag = m["learner_policy_lag_versions"]
        self.received = m["learner_rollouts_received"]
        self.actor_steps = m["learner_actor_env_steps"]
        self.actor_seconds = m["learner_actor_collect_seconds"]
        self.env_steps = m["learner_env_steps"]
        self.bad_batches = m["learner_bad_batches"]
        self.checkpoint_failures = m["learner_checkpoint_failures"]
        self.report = PrometheusReport(svc.run, m)


class LearnerService(Service):
    def __init__(
        self,
        cfg: RunConfig,
        run_dir: Path,
        router: str,
        metrics_port: int | None = None,
        threads: int = 0,
        credentials: Credentials | None = None,
    ) -> None:
        """``threads``: torch threads for the update (0: ``trainer.torch_threads``)."""
        super().__init__(
            "learner", cfg.name, router, cfg.cluster.drop_log_s, credentials,
            cfg.cluster.max_message_bytes,
        )  # fmt: skip
        self.cfg, self.run_dir = cfg, Path(run_dir)
        if threads := threads or cfg.trainer.torch_threads:
            torch.set_num_threads(threads)
        torch.manual_seed(cfg.seed)
        self.alg = CTSPPO(cfg, cfg.trainer.device)
        self.ckpt_dir = self.run_dir / "checkpoints"
        self.iteration = 0
        # highest curriculum level any slot has held, per terrain (kept in checkpoints)
        self.max_level: dict[str, int] = {}
        self._max_level_lock = threading.Lock()
        if (restored := restore_newest(self.alg, cfg, self.ckpt_dir)) is not None:
            self.iteration, path = restored
            self.max_level = dict(load_checkpoint(path).get("curriculum_max_level", {}))
            log.info("resumed from %s at iteration %d", path, self.iteration)
        self.metrics = LearnerMetrics(self, cfg.cluster.max_policy_lag)
        # a resumed learner shows where it is before its first iteration; counters from 0
        self.metrics.iteration.labels(cfg.name).set(self.iteration)
        for counter in (self.metrics.env_steps, self.metrics.bad_batches):
            counter.labels(cfg.name)
        default_port = cfg.cluster.metrics_port_learner
        self.metrics_port = default_port if metrics_port is None else metrics_port
        # at most this many env-steps wait: more would be older than the allowed lag anyway
        limit = (cfg.cluster.max_policy_lag + 2) * cfg.cluster.learner_batch_env_steps
        self.inbox = RolloutInbox(limit, cfg.cluster.learner_queue_bytes)
        self._share = 0  # chunks per actor asked for in the last weights
        self._weights = weights_message(self.alg.policy, self.session_id, self.iteration)
        self._weights_lock = threading.Lock()
        self._config_msg = encode(CONFIG, ConfigReply(config=cfg.model_dump(mode="json")))
        self.writer: SummaryWriter | None = None  # TensorBoard, from ``start``

    # ------------------------------------------------------------------ transport
    def start(self) -> None:
        s = self.open_session()
        k = self.keys
        self.ensure_alone(k.learners_alive, "a learner")
        self.serve_metrics(self.metrics_port)  # after: a refused second learner binds nothing
        # the in-process trainer's scalars, by iteration (``report.iteration_scalars``)
        self.writer = SummaryWriter(self.run_dir / "tensorboard", flush_secs=TENSORBOARD_FLUSH_S)
        self.declare(
            s.declare_queryable(k.config, self.guard("config", self._on_config_query)),
            s.declare_queryable(k.weights_latest, self.guard("weights", self._on_weights_query)),
            s.declare_subscriber(k.rollouts, self.guard("rollout", self._on_rollout)),
            s.declare_subscriber(
                k.curriculum_summary, self.guard("curriculum_summary", self._on_summary)
            ),
            s.liveliness().declare_subscriber(
                k.actors_alive, self.guard("liveliness", self._on_actor_alive), history=True
            ),
        )
        self._pub_weights = s.declare_publisher(k.weights)
        self.declare(self._pub_weights)
        self.announce(self.session_id)  # before the weights: actors take only a live learner's
        self._pub_weights.put(self._weights)
        log.info(
            "learner of run %s at iteration %d, router %s",
            self.cfg.name,
            self.iteration,
            self.router,
        )

    def _on_config_query(self, query: zenoh.Query) -> None:
        query.reply(query.key_expr, self._config_msg)

    def _on_weights_query(self, query: zenoh.Query) -> None:
        with self._weights_lock:
            payload = self._weights
        query.reply(query.key_expr, payload)

    def _on_actor_alive(self, sample: zenoh.Sample) -> None:
        if is_wildcard(sample.key_expr):
            self.drops.drop("liveliness", "wildcard_key", str(sample.key_expr)[:200])
            return
        actor, session = Keys.actor_token(str(sample.key_expr))
        if sample.kind != zenoh.SampleKind.PUT:
            self.inbox.token_went(actor, session)
        elif (n := self.inbox.token_appeared(actor, session)) > 1:
            log.warning("actor id %s is used by %d processes: only the first "
                        "one's chunks are taken", actor, n)  # fmt: skip

    def _on_rollout(self, sample: zenoh.Sample) -> None:
        try:
            chunk = decode_chunk(sample.payload.to_bytes(), self.cfg)
        except DecodeError as err:
            self.drops.drop("rollout", err.reason, err.detail)
            return
        refused = self.inbox.refused(str(sample.key_expr), chunk.header)
        h = chunk.header
        if refused:
            self.drops.drop("rollout", refused, f"{h.actor} session {h.session} chunk {h.chunk}")
            return
        self._arrive(chunk)

    def _arrive(self, chunk: Chunk) -> None:
        """A decoded chunk: queued, or dropped (too old, too new, queue full) and counted."""
        h = chunk.header
        reason = self.inbox.admit(chunk, self._lag_reason(h.policy_version))
        if reason == "queue_full":  # actors outpace the learner: it would go stale here
            detail = f"{self.inbox.queued_steps} env-steps, {self.inbox.queued_bytes} bytes queued"
            self.drops.drop("rollout", reason, detail)
        elif reason:
            detail = f"version {h.policy_version}, learner {self.iteration}"
            self.drops.drop("rollout", reason, detail)

    def _on_summary(self, sample: zenoh.Sample) -> None:
        self._take_summary(sample.payload.to_bytes())

    def _take_summary(self, payload: bytes) -> None:
        try:
            summary, _ = decode(payload, CURRICULUM_SUMMARY, self.cfg.cluster.max_message_bytes)
        except DecodeError as err:
            self.drops.drop("curriculum_summary", err.reason, err.detail)
            return
        levels = level_scalars(summary.mean_level)  # known terrains only
        self.metrics.report.write(levels)
        if self.writer is not None:
            write_tensorboard(self.writer, levels, self.iteration)
        with self._max_level_lock:
            for terrain, counts in summary.level_counts.items():
                held = [lv for lv, c in enumerate(counts[:NUM_LEVELS]) if c > 0]
                if terrain in TRAIN_TASKS and held:
                    self.max_level[terrain] = max(self.max_level.get(terrain, 0), max(held))

    def _lag_reason(self, version: int) -> str | None:
        if version > self.iteration:
            return "future_version"
        if self.iteration - version > self.cfg.cluster.max_policy_lag:
            return "stale"
        return None

    # ------------------------------------------------------------------ iterations
    def next_batch(self, timeout_s: float = 0.5) -> tuple[list[Chunk], RolloutBatch] | None:
        """Queued chunks until they hold a batch's worth of env-steps; None on stop."""
        want = self.cfg.cluster.learner_batch_env_steps
        taken: list[Chunk] = []
        batches: list[RolloutBatch] = []
        last_publish = time.monotonic()
        while sum(c.header.num_steps * c.header.num_envs for c in taken) < want:
            if self.stopping.is_set():
                return None
            if time.monotonic() - last_publish > REPUBLISH_S:  # e.g. actors that missed it
                self._publish_weights()  # with what is in flight now: some may have dropped
                last_publish = time.monotonic()
            chunk = self.inbox.take(timeout_s)
            if chunk is None:
                continue
            reason = self._lag_reason(chunk.header.policy_version)
            if reason:  # went stale while queued
                self.drops.drop("rollout", reason, "while queued")
                continue
            try:
                batches.append(chunk_batch(chunk, self.cfg))
            except DecodeError as err:
                self.drops.drop("rollout", err.reason, err.detail)
                continue
            taken.append(chunk)
        return taken, concat_envs(batches)

    def step(self) -> UpdateStats | None:
        """One iteration: wait for a batch, update, publish, checkpoint."""
        t_wait = time.perf_counter()
        got = self.next_batch()
        if got is None:
            return None
        chunks, batch = got
        t0 = time.perf_counter()
        try:
            stats = self.alg.update(batch)
        except BadBatchError as err:  # the update was undone: nothing of the batch stays
            self.metrics.bad_batches.labels(self.cfg.name).inc()
            for _ in chunks:
                self.drops.drop("rollout", "bad_batch", str(err))
            return None
        update_s = time.perf_counter() - t0
        self.iteration += 1
        self._share = self._chunks_per_actor(chunks)
        self._publish_weights()
        self._record(chunks, batch, stats, update_s, time.perf_counter() - t_wait)
        if self.iteration % self.cfg.trainer.save_interval == 0:
            self.save()
        return stats

    def _record(
        self,
        chunks: list[Chunk],
        batch: RolloutBatch,
        s: UpdateStats,
        update_s: float,
        wall_s: float,
    ) -> None:
        m, run = self.metrics, self.cfg.name
        samples = batch.num_steps * batch.num_envs
        m.iteration.labels(run).set(self.iteration)
        m.env_steps.labels(run).inc(samples)
        rewards = reward_per_task(batch)
        episodes = [e for c in chunks for e in c.header.episodes]
        std = float(self.alg.policy.distribution.std_param.detach().mean())
        rate = samples / max(wall_s, 1e-9)
        scalars = iteration_scalars(s, rewards, episodes, std, update_s, rate)
        m.report.write(scalars)
        if self.writer is not None:
            write_tensorboard(self.writer, scalars, self.iteration)
        for c in chunks:  # per-actor counters: of the chunks used only
            m.received.labels(run, c.header.actor).inc()
            m.actor_steps.labels(run, c.header.actor).inc(c.header.num_steps * c.header.num_envs)
            m.actor_seconds.labels(run, c.header.actor).inc(c.header.seconds)
            m.lag.labels(run).observe(self.iteration - 1 - c.header.policy_version)
        stale = sum(v for (_, r), v in self.drops.counts().items() if r == "stale")
        progress = Progress(
            iteration=self.iteration,
            samples_per_s=rate,
            update_s=update_s,
            mean_reward=float(batch.rewards.mean()),
            reward_per_task=rewards,
            episodes=len(episodes),
            actors=sorted({c.header.actor for c in chunks}),
            dropped_stale=stale,
        )
        assert self.session is not None
        self.session.put(self.keys.progress, encode(PROGRESS, progress))
        log.info(
            "it %d | %.0f env-steps/s | update %.2f s | reward/step %+.4f | actors %s",
            self.iteration,
            progress.samples_per_s,
            update_s,
            progress.mean_reward,
            ",".join(progress.actors),
        )

    def _chunks_per_actor(self, chunks: list[Chunk]) -> int:
        """Each actor's share of a batch, in chunks, rounded up so that the batch is always
        filled. An actor keeps at most its share and one more chunk in flight (sent, not
        yet used or dropped here; ``services/actor/pacing.py``), or its share alone when
        ``max_policy_lag`` is 0 (the hand-off)."""
        per_actor: dict[str, list[int]] = {}
        for c in chunks:
            per_actor.setdefault(c.header.actor, []).append(c.header.num_steps * c.header.num_envs)
        one_each = sum(sum(v) / len(v) for v in per_actor.values())  # env-steps, one chunk each
        return math.ceil(self.cfg.cluster.learner_batch_env_steps / one_each)

    def _publish_weights(self) -> None:
        """Publish the policy's weights at this iteration, with each actor's share and the
        chunks the learner is done with (``RolloutInbox.chunks_done``); also what a query
        of the latest weights gets."""
        payload = weights_message(
            self.alg.policy, self.session_id, self.iteration, self._share,
            self.inbox.chunks_done(),
        )  # fmt: skip
        with self._weights_lock:
            self._weights = payload
        self._pub_weights.put(payload)

    def save(self) -> Path | None:
        """Write a checkpoint; on failure (a full disk, a non-finite state) log and count
        it and return None: training goes on, the previous checkpoints stay."""
        state = learner_state(self.cfg, self.iteration, self.alg)
        with self._max_level_lock:
            state["curriculum_max_level"] = dict(self.max_level)
        try:
            return save_checkpoint(
                self.ckpt_dir, self.iteration, state, self.cfg.trainer.keep_checkpoints
            )
        except (WriteError, NonFiniteStateError) as err:
            reason = "write_error" if isinstance(err, WriteError) else "non_finite"
            self.metrics.checkpoint_failures.labels(self.cfg.name, reason).inc()
            log.error("checkpoint of iteration %d not written: %s", self.iteration, err)
            return None

    def serve(self) -> None:
        """Iterate until stopped (SIGTERM/SIGINT) or ``trainer.iterations`` are done."""
        while not self.stopping.is_set() and self.iteration < self.cfg.trainer.iterations:
            self.step()
        if self.complete():
            log.info("%s", self.complete_message())

    def complete(self) -> bool:
        """Whether the run has done its ``trainer.iterations``."""
        return self.iteration >= self.cfg.trainer.iterations

    def complete_message(self) -> str:
        return (
            f"run {self.cfg.name} is complete: {self.iteration} iterations of "
            f"trainer.iterations {self.cfg.trainer.iterations}; to train on, start it again "
            "with more (--iterations N, or CTS_ITERATIONS)"
        )

    def on_close(self) -> None:
        if self.iteration and self.announced and not self.yielded:  # it ran, and alone
            self.save()
        if self.writer is not None:
            self.writer.close()
        log.info("learner stopped at iteration %d", self.iteration)
