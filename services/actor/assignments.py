"""Default env assignments, for an env whose slots no curriculum service hands out (the
in-process trainer, or an actor while the curriculum service is unreachable)."""

from __future__ import annotations

import numpy as np

from common.config import STUDENT, TEACHER, TRAIN_TASKS, RunConfig


def fixed_assignments(cfg: RunConfig, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    """(task [N], level [N], group [N]) for the in-process trainer: tasks cycle over the
    envs and the first ``round(student_fraction * N)`` envs are students, so the student
    group covers every task once it has at least as many envs as there are tasks."""
    n = cfg.env.num_envs
    ids = np.array([TRAIN_TASKS.index(t) for t in cfg.trainer.tasks])
    task = ids[np.arange(n) % len(ids)]
    level = rng.integers(0, cfg.trainer.max_initial_level + 1, n)
    group = np.full(n, TEACHER, np.int8)
    group[: round(cfg.student_fraction * n)] = STUDENT
    return task, level, group
