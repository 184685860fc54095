"""Default env assignments, for an actor's envs while no curriculum service hands out slots
(it is unreachable): the curriculum's own slot layout, so that the student group is the
same either way."""

from __future__ import annotations

from fractions import Fraction

import numpy as np

from common.tasks import TRAIN_TASKS
from cts.config import RunConfig
from cts.curriculum_state import slot_layout


def fixed_assignments(cfg: RunConfig, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    """(task [N], level [N], group [N]): env i as curriculum slot i would be laid out
    (``slot_layout``), levels drawn from 0..``trainer.max_initial_level``."""
    n = cfg.env.num_envs
    tasks = tuple(TRAIN_TASKS.index(t) for t in cfg.trainer.tasks)
    fraction = Fraction(cfg.student_fraction).limit_denominator(1_000_000)
    layout = np.array([slot_layout(i, tasks, fraction) for i in range(n)]).reshape(n, 2)
    level = rng.integers(0, cfg.trainer.max_initial_level + 1, n)
    return layout[:, 0], level, layout[:, 1].astype(np.int8)
