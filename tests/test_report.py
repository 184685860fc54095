"""One report of an iteration: the same figures reach TensorBoard and Prometheus."""

from __future__ import annotations

from batches import random_batch, small_config

from common.messages import EpisodeSummary
from common.service import Service
from common.tasks import TRAIN_TASKS
from cts.algorithms.cts_ppo import UpdateStats
from cts.runners.report import (
    METRICS,
    REPORT_METRICS,
    PrometheusReport,
    iteration_scalars,
    level_scalars,
    reward_per_task,
    write_tensorboard,
)


class Writer:
    def __init__(self) -> None:
        self.scalars: dict[str, float] = {}

    def add_scalar(self, tag: str, value: float, step: int) -> None:
        self.scalars[tag] = value


def stats() -> UpdateStats:
    return UpdateStats(
        surrogate_teacher=-0.1, value_loss=0.5, kl=0.01, learning_rate=1e-3, skipped_steps=2,
        value_loss_per_task=[0.1 * k for k in range(len(TRAIN_TASKS))],
        expert_usage_per_task=[[0.25, 0.75]] * len(TRAIN_TASKS),
    )  # fmt: skip


def test_reward_per_task_is_the_mean_reward_of_each_tasks_samples() -> None:
    batch = random_batch(small_config(), t=4, n=6, s=1)
    got = reward_per_task(batch)
    assert list(got) == ["flat", "ascend", "descend", "gap", "climb_up", "climb_down"]
    for k, name in enumerate(got):  # env j runs task j mod 6
        assert got[name] == float(batch.rewards[:, k].mean())


def test_tensorboard_and_prometheus_receive_the_same_figures() -> None:
    batch = random_batch(small_config(), t=4, n=6, s=1)
    episodes = [EpisodeSummary(task=1, length=n, ret=r) for n, r in ((10, 2.0), (30, 4.0))]
    scalars = iteration_scalars(stats(), reward_per_task(batch), episodes, 0.8, 0.5, 1000.0)
    scalars += level_scalars({"flat": 1.5, "unknown": 3.0})
    assert {x.metric for x in scalars} == set(METRICS)
    writer = Writer()
    write_tensorboard(writer, scalars, step=7)
    svc = Service("learner", "r", "tcp/127.0.0.1:1")
    PrometheusReport(svc.run, svc.metrics(REPORT_METRICS)).write(scalars)
    samples = {
        (s.name, tuple(v for k, v in sorted(s.labels.items()) if k != "run")): s.value
        for family in svc.registry.collect() for s in family.samples
    }  # fmt: skip
    assert writer.scalars["episode_length_steps/ascend"] == 20.0
    assert writer.scalars["episode_return/ascend"] == 3.0
    assert writer.scalars["skipped_steps"] == 2.0
    assert "curriculum_level_mean/unknown" not in writer.scalars
    for x in scalars:
        names = METRICS[x.metric][1]
        labels = tuple(v for _, v in sorted(zip(names, x.labels, strict=True)))
        assert samples[(f"learner_{x.metric}", labels)] == writer.scalars[x.tag], x.tag
