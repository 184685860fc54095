"""One report of a learner iteration, written to TensorBoard (the in-process trainer) and to
Prometheus (the learner service) alike.

``iteration_scalars`` turns an update's ``UpdateStats``, its batch and the episodes that
ended in it into named scalars; ``METRICS`` names each scalar's meaning and labels once
(``REPORT_METRICS``: the same as the learner service's gauges). A scalar
``("loss", ("value_loss",))`` is the TensorBoard tag ``loss/value_loss`` and the Prometheus
sample ``learner_loss{run=..., loss="value_loss"}``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from torch.utils.tensorboard import SummaryWriter

from common.messages import EpisodeSummary
from common.metrics import GAUGE, Metric, MetricSpec
from common.tasks import TRAIN_TASKS
from cts.algorithms.cts_ppo import LOSS, UpdateStats, stats_marked
from cts.storage.rollout import RolloutBatch

# metric -> (description, label names)
METRICS: dict[str, tuple[str, tuple[str, ...]]] = {
    "loss": ("Losses of the last update", ("loss",)),
    "task_value_loss": ("Value loss of the last update per task head", ("terrain",)),
    "kl": ("Mean KL of the last update", ()),
    "learning_rate": ("Learning rate", ()),
    "router_entropy": ("Router entropy (nats)", ()),
    "expert_usage": ("Mean router weight", ("terrain", "expert")),
    "policy_std": ("Mean action std of the policy", ()),
    "skipped_steps": ("Optimiser steps skipped for a non-finite loss or gradient", ()),
    "mean_reward": ("Mean reward per env-step", ("terrain",)),
    "episode_length_steps": ("Mean episode length", ("terrain",)),
    "episode_return": ("Mean episode return (summed reward)", ("terrain",)),
    "update_seconds": ("Last update's time", ()),
    "samples_per_second": ("Env-steps learned per second", ()),
    "curriculum_level_mean": ("Mean curriculum level", ("terrain",)),
}
LOSSES = stats_marked(LOSS)  # the loss fields of UpdateStats
PREFIX = "learner_"  # of the report's gauges in Prometheus
REPORT_METRICS: tuple[MetricSpec, ...] = tuple(
    MetricSpec(PREFIX + m, GAUGE, doc, labels) for m, (doc, labels) in METRICS.items()
)


@dataclass(frozen=True)
class Scalar:
    metric: str  # a key of METRICS
    labels: tuple[str, ...]  # one value per label name of the metric
    value: float

    @property
    def tag(self) -> str:
        return "/".join((self.metric, *self.labels))


def reward_per_task(batch: RolloutBatch) -> dict[str, float]:
    """Mean reward per env-step of each training task in the batch."""
    task = batch.task[:-1]
    return {
        name: float(batch.rewards[task == k].mean())
        for k, name in enumerate(TRAIN_TASKS)
        if (task == k).any()
    }


def iteration_scalars(
    s: UpdateStats,
    rewards: dict[str, float],
    episodes: list[EpisodeSummary],
    policy_std: float,
    update_s: float,
    samples_per_s: float,
) -> list[Scalar]:
    """Every per-iteration scalar of one update; ``rewards`` is ``reward_per_task`` of its
    batch, ``episodes`` those that ended in it."""
    out = [Scalar("loss", (name,), getattr(s, name)) for name in LOSSES]
    out += [
        Scalar("kl", (), s.kl),
        Scalar("learning_rate", (), s.learning_rate),
        Scalar("router_entropy", (), s.router_entropy),
        Scalar("policy_std", (), policy_std),
        Scalar("skipped_steps", (), float(s.skipped_steps)),
        Scalar("update_seconds", (), update_s),
        Scalar("samples_per_second", (), samples_per_s),
    ]
    for k, name in enumerate(TRAIN_TASKS):
        out.append(Scalar("task_value_loss", (name,), s.value_loss_per_task[k]))
        if name in rewards:
            out.append(Scalar("mean_reward", (name,), rewards[name]))
            usage = s.expert_usage_per_task[k]
            out += [Scalar("expert_usage", (name, str(e)), u) for e, u in enumerate(usage)]
        ended = [e for e in episodes if e.task == k]
        if ended:
            length, ret = np.mean([e.length for e in ended]), np.mean([e.ret for e in ended])
            out.append(Scalar("episode_length_steps", (name,), float(length)))
            out.append(Scalar("episode_return", (name,), float(ret)))
    return out


def level_scalars(mean_level: dict[str, float]) -> list[Scalar]:
    """The curriculum's mean level per training task."""
    return [
        Scalar("curriculum_level_mean", (t,), v) for t, v in mean_level.items() if t in TRAIN_TASKS
    ]


def write_tensorboard(writer: SummaryWriter, scalars: list[Scalar], step: int) -> None:
    for x in scalars:
        writer.add_scalar(x.tag, x.value, step)


class PrometheusReport:
    """Writes scalars to the gauges ``learner_<metric>`` (``REPORT_METRICS``) of ``run``."""

    def __init__(self, run: str, gauges: dict[str, Metric]) -> None:
        self.run = run
        self.gauges = {m: gauges[PREFIX + m] for m in METRICS}

    def write(self, scalars: list[Scalar]) -> None:
        for x in scalars:
            self.gauges[x.metric].labels(self.run, *x.labels).set(x.value)
