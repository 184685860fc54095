"""The curriculum rule where the episodes run.

As an env's episode ends, before the env resets, the slot's next level is drawn by the
paper's rule (``common.curriculum_rule.next_level``) and set as the env's next assignment,
so that the new level applies to the very next episode. The outcome carries that level to
whoever keeps the curriculum's state (the curriculum service, or the in-process trainer's
``CurriculumState``), which records it. The actor service and the in-process trainer both
call ``advance_levels`` from ``Go1VecEnv.on_episode_end``.
"""

from __future__ import annotations

import numpy as np

from common.curriculum_rule import next_level
from common.messages import Outcome
from common.tasks import TRAIN_TASKS
from sim.env import EpisodeOutcome, Go1VecEnv


def advance_levels(
    env: Go1VecEnv,
    outcomes: list[EpisodeOutcome],
    slots: np.ndarray,
    rng: np.random.Generator,
    keep: np.ndarray | None = None,
    first_episode: int = 0,
) -> list[Outcome]:
    """Draw the next level of each finished training-task episode and set it for its env's
    next episode, except where ``keep[env]`` (bool [N]: another assignment is pending
    there). ``slots`` [N] int: the global slot each env's finished episode ran, -1 for
    none. Returns the outcomes of envs with a slot, each with its drawn ``next_level``,
    numbered from ``first_episode`` on; episodes on evaluation terrains keep their level and
    give no outcome."""
    records = []
    for o in outcomes:
        if o.task >= len(TRAIN_TASKS):
            continue
        level = next_level(o.level, o.success, o.failure, rng)
        if keep is None or not keep[o.slot]:
            env.assign(np.array([o.slot]), o.task, level, o.group)
        slot = int(slots[o.slot])
        if slot >= 0:
            records.append(
                Outcome(
                    slot=slot, episode=first_episode + len(records), task=o.task,
                    level=o.level, group=o.group, success=o.success, failure=o.failure,
                    length=o.length, next_level=level,
                )
            )  # fmt: skip
    return records


def hand_over(
    env: Go1VecEnv, records: list[Outcome], slot: np.ndarray, pending_slot: np.ndarray
) -> None:
    """Where a finished episode's slot moves to another env of this actor (a new lease deals
    the actor's slots out anew) and that env has yet to start it, it starts at the level
    just drawn. ``slot`` / ``pending_slot`` [N] int: the global slot each env runs now and
    will run from its next episode."""
    waiting = {int(s): e for e, s in enumerate(pending_slot) if s >= 0 and slot[e] != s}
    for r in records:
        e = waiting.get(r.slot)
        if e is not None:
            env.assign(np.array([e]), r.task, r.next_level, r.group)
