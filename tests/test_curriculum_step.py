"""The curriculum rule where episodes end: levels drawn, set for the next episode, handed
over when a new lease deals the actor's slots out anew."""

from __future__ import annotations

import numpy as np

from common.tasks import STUDENT, TEACHER, TERRAINS
from cts.config import make_config
from sim.curriculum_step import advance_levels, hand_over
from sim.env import EpisodeOutcome, Go1VecEnv

ASCEND, ROUGH = TERRAINS.index("ascend"), TERRAINS.index("rough")


def outcome(
    env_index: int, task: int, level: int, success: bool, group: int = TEACHER
) -> EpisodeOutcome:
    return EpisodeOutcome(
        slot=env_index, task=task, level=level, group=group, success=success,
        failure=not success, terminated=not success, timed_out=success, blew_up=False,
        ended_by="time_limit" if success else "trunk_contact", leg_contact=False,
        distance=1.0, commanded_distance=1.0, length=100,
    )  # fmt: skip


def make_env() -> Go1VecEnv:
    return Go1VecEnv(make_config().env, seed=0, num_envs=3)


def test_a_finished_episode_sets_its_envs_next_level_and_reports_it() -> None:
    env = make_env()
    env.assign(np.arange(3), ASCEND, 2, TEACHER)
    slots = np.array([7, -1, 9])
    done = [outcome(0, ASCEND, 2, True), outcome(1, ASCEND, 2, False), outcome(2, ROUGH, 2, True)]
    records = advance_levels(env, done, slots, np.random.default_rng(0))
    _, level, _ = env.next_assignment()
    assert [r.slot for r in records] == [7]  # env 1 has no slot, rough is evaluation only
    assert records[0].next_level == level[0] and records[0].level == 2
    assert level[1] in (0, 1)  # a failure: down one level, or back to 0
    assert level[2] == 2  # an evaluation terrain keeps its level


def test_a_slot_dealt_to_another_env_starts_there_at_the_level_just_drawn() -> None:
    env = make_env()
    slot = np.array([10, 11, 12])
    pending = np.array([11, 10, 12])  # a new lease swapped slots 10 and 11
    env.assign(np.array([0]), ASCEND, 4, STUDENT)  # env 0 will run slot 11 at its level 4
    env.assign(np.array([1]), ASCEND, 2, STUDENT)  # env 1 will run slot 10 at level 2
    env.assign(np.array([2]), ASCEND, 1, STUDENT)
    rng = np.random.default_rng(3)
    done = [outcome(0, ASCEND, 2, True, STUDENT)]  # env 0 ends slot 10's episode at level 2
    records = advance_levels(env, done, slot, rng, keep=pending != slot)
    hand_over(env, records, slot, pending)
    _, level, group = env.next_assignment()
    assert records[0].slot == 10
    assert level[0] == 4  # env 0 goes on to slot 11 as leased
    assert level[1] == records[0].next_level and group[1] == STUDENT
    assert level[2] == 1
