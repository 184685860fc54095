"""Message headers and small messages (pydantic).

Every message is packed by ``common.wire.encode`` under its channel (``common.channels``: its
kind, key, limits, sender and receivers). A rollout chunk's arrays are the ``RolloutBatch``
fields (specs: ``cts.storage.rollout``).
"""

from __future__ import annotations

from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field

from common.ids import ID_PATTERN, SESSION_PATTERN
from common.tasks import NUM_LEVELS, TRAIN_TASKS

ActorId = str
ActorName = Annotated[str, Field(pattern=ID_PATTERN)]
STATE_FORMAT = 1  # of CurriculumStateMsg


class _Msg(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


# ---------------------------------------------------------------------- learner <-> actors
class EpisodeSummary(_Msg):
    task: int = Field(ge=0, lt=len(TRAIN_TASKS))
    length: int = Field(ge=0)
    ret: float  # summed reward of the episode


class RolloutHeader(_Msg):
    actor: ActorId = Field(pattern=ID_PATTERN)
    session: str = Field(pattern=SESSION_PATTERN, description="the actor's session id")
    chunk: int = Field(ge=0, description="the actor session's chunk counter, from 0")
    policy_version: int = Field(ge=0, description="oldest weights version in the chunk")
    num_steps: int = Field(ge=1)
    num_envs: int = Field(ge=1)
    num_students: int = Field(ge=0)
    seconds: float = Field(ge=0, description="wall time the actor spent on the chunk")
    episodes: list[EpisodeSummary] = []


class ConfigReply(_Msg):
    """The run's config as plain data (the learner's answer to a config query)."""

    config: dict


class WeightsHeader(_Msg):
    version: int = Field(ge=0, description="policy version = learner iteration")
    learner_session: str = Field(pattern=SESSION_PATTERN, description="the learner's session id")
    published_at: float = Field(0.0, description="sender's wall clock at publishing, s")
    chunks_per_actor: int = Field(
        0, ge=0, description="an actor's share of a batch, in chunks (0: no limit)"
    )
    chunks_done: dict[Annotated[str, Field(pattern=ID_PATTERN)], int] = Field(
        default_factory=dict,
        description="per actor, its last chunk received less those still queued: the "
        "chunks it sent after that number are in flight (not yet used or dropped)",
    )


class Progress(_Msg):
    """One learner iteration, for dashboards and the cluster's console."""

    iteration: int
    samples_per_s: float
    update_s: float
    mean_reward: float  # per env-step, over the batch
    reward_per_task: dict[str, float]
    episodes: int
    actors: list[ActorId]
    dropped_stale: int


# ---------------------------------------------------------------------- curriculum <-> actors
class SlotAssignment(_Msg):
    slot: int = Field(ge=0, description="global slot id, owned by the curriculum service")
    task: int = Field(ge=0, lt=len(TRAIN_TASKS))
    level: int = Field(ge=0, lt=NUM_LEVELS)
    group: int = Field(ge=0, le=1, description="0 teacher, 1 student")


class AssignRequest(_Msg):
    actor: ActorId = Field(pattern=ID_PATTERN)
    session: str = Field(pattern=SESSION_PATTERN, description="the actor's session id")
    num_slots: int = Field(ge=1, le=4096)


class Assignments(_Msg):
    """Slots leased to an actor, with their levels: the reply to ``AssignRequest``."""

    actor: ActorId = Field(pattern=ID_PATTERN)
    slots: list[SlotAssignment]


class Outcome(_Msg):
    """A finished episode of one slot, as the actor's env reported it, and the level the
    actor drew for the slot's next episode by the curriculum rule (already in effect)."""

    slot: int = Field(ge=0)
    episode: int = Field(ge=0, description="the actor session's episode counter, from 0")
    task: int = Field(ge=0, lt=len(TRAIN_TASKS))
    level: int = Field(ge=0, lt=NUM_LEVELS)
    group: int = Field(ge=0, le=1)
    success: bool
    failure: bool
    length: int = Field(ge=0)
    next_level: int = Field(ge=0, lt=NUM_LEVELS)


class Outcomes(_Msg):
    actor: ActorId = Field(pattern=ID_PATTERN)
    session: str = Field(pattern=SESSION_PATTERN, description="the actor's session id")
    outcomes: list[Outcome]


class CurriculumSummary(_Msg):
    """Levels per terrain (training tasks, by name) over all slots."""

    mean_level: dict[str, float]
    level_counts: dict[str, list[int]]  # [NUM_LEVELS] slots at each level
    success_rate: dict[str, float]  # over the outcomes received so far
    episodes: dict[str, int]
    free_slots: int
    leased_slots: int


# ---------------------------------------------------------------------- curriculum state
class SlotState(_Msg):
    slot: int = Field(ge=0)
    task: int = Field(ge=0, lt=len(TRAIN_TASKS))
    level: int = Field(ge=0, lt=NUM_LEVELS)
    group: int = Field(ge=0, le=1)
    actor: ActorName | None = Field(None, description="the actor holding the lease")
    last_actor: ActorName | None = Field(None, description="the last actor that held it")
    ran: bool = Field(True, description="an episode of it was recorded (older files: True)")


class TaskCounters(_Msg):
    episodes: int = Field(0, ge=0)
    successes: int = Field(0, ge=0)
    failures: int = Field(0, ge=0)


class CurriculumStateMsg(_Msg):
    """The full state: the reply of the ``curriculum_state`` queryable (kind
    ``CURRICULUM_STATE``) and, as JSON, the state file."""

    format: int = STATE_FORMAT
    run: str
    slots: list[SlotState]
    counters: dict[str, TaskCounters] = Field(description="by training-task name")
    ignored: dict[str, int] = Field(default_factory=dict, description="outcomes, by reason")
    unconfirmed: list[ActorName] = Field(
        default_factory=list, description="actors whose restored leases await confirmation"
    )
