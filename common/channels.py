"""The channels between the services: one row per message, and one per liveliness token.

A row names everything about a message: its kind (the envelope's ``kind``), its model, its
key under ``cts/<run>/``, its size limits, the role that sends it and the roles that receive
it. The wire limits (``WIRE_LIMITS``), the keys (``common.keys.Keys``), the router's access
rules (``services/router/access_control.py``) and the table in ``docs/architecture.md``
(``python -m common.channels``) are derived from these rows; ``common.wire.encode`` and
``decode`` take a row. A new message is one row here and its model in ``common/messages.py``.

How a message travels (``how``):

    put    the sender publishes on the key, the receivers subscribe to it
    reply  the receivers query the key, the sender answers (the query carries no payload)
    query  the sender's query carries it, the receiver answers on the same key

A ``*`` in a key that an actor sends on stands for the actor's own id: an actor identity may
send there for its id only (``own_keys``).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType

from pydantic import BaseModel

from common.messages import (
    Assignments,
    AssignRequest,
    ConfigReply,
    CurriculumStateMsg,
    CurriculumSummary,
    Outcomes,
    Progress,
    RolloutHeader,
    WeightsHeader,
)
from common.wire import WireLimits

PUT, REPLY, QUERY = "put", "reply", "query"
ACTOR, LEARNER, CURRICULUM, OBSERVER = "actor", "learner", "curriculum", "observer"


@dataclass(frozen=True)
class Channel:
    """One message: how it is packed, where it travels and who may send and hear it."""

    kind: str
    model: type[BaseModel]
    key: str  # under cts/<run>/; in a key an actor sends on, "*" is the actor's id
    how: str  # PUT, REPLY or QUERY (module docstring)
    sender: str
    receivers: tuple[str, ...]
    limits: WireLimits
    what: str  # one line for the docs


@dataclass(frozen=True)
class Token:
    """A liveliness token: its key under ``cts/<run>/``, the role that declares it and the
    roles that watch it. A token key is ``alive/<role>/...`` (``common.keys.Keys.alive``)."""

    key: str
    owner: str
    watchers: tuple[str, ...]
    what: str


# The largest real messages, with room to spare (their tests decode messages of these sizes):
_EPISODES = 1 << 17  # episodes in one chunk: one per env-step of 24 steps x 4096 envs, 98304
_SLOTS = 1 << 17  # slots in a curriculum state (cluster.max_slots <= 65536)
_ACTORS = 4096  # actors of one run
_SLOT_ASSIGNMENTS = 1 << 13  # an assignment reply (AssignRequest asks for <= 4096 slots)
_ARRAYS = 1 << 30  # rollouts and weights: cluster.max_message_bytes is the cap
_NAME = 256  # strings other than the config's: keys, ids (<= 64), tasks, dtypes

# ~70 parameters (shapes of <= 4 dims), chunks_done: one entry per actor
_WEIGHTS_LIMITS = WireLimits(_ARRAYS, 1 << 16, 6, 16, 4 * _ACTORS, _NAME, _ARRAYS)
_EVERYONE = (ACTOR, LEARNER, CURRICULUM, OBSERVER)

# fmt: off
ROLLOUT = Channel(
    "rollout", RolloutHeader, "rollout/*", PUT, ACTOR, (LEARNER,),
    # header (<= 64 fields) with an EpisodeSummary map (7 elements) per episode; 17 arrays
    WireLimits(_ARRAYS, 8 * _EPISODES + 4096, 6, _EPISODES, 64, _NAME, _ARRAYS),
    "a rollout chunk: T steps of the actor's envs, with the behaviour policy's outputs",
)
OUTCOMES = Channel(
    "outcomes", Outcomes, "outcomes/*", PUT, ACTOR, (CURRICULUM,),
    # one Outcome map (19 elements) per episode of a chunk
    WireLimits(1 << 25, 24 * _EPISODES, 6, _EPISODES, 64, _NAME, 0),
    "finished episodes per slot and the levels drawn for the next ones",
)
WEIGHTS = Channel(
    "weights", WeightsHeader, "weights", PUT, LEARNER, (ACTOR, OBSERVER), _WEIGHTS_LIMITS,
    "new policy weights, versioned, with each actor's chunks done",
)
WEIGHTS_LATEST = Channel(
    "weights", WeightsHeader, "weights/latest", REPLY, LEARNER, (ACTOR, OBSERVER),
    _WEIGHTS_LIMITS, "the latest weights, for an actor that starts or missed some",
)
CONFIG = Channel(
    "config", ConfigReply, "config", REPLY, LEARNER, (ACTOR, CURRICULUM, OBSERVER),
    # the run's config as plain data: ~1000 elements, 8 deep, paths as strings
    WireLimits(1 << 20, 1 << 16, 16, 256, 256, 4096, 0),
    "the run's config, as plain data",
)
ASSIGN_REQUEST = Channel(
    "assign_request", AssignRequest, "curriculum/assign", QUERY, ACTOR, (CURRICULUM,),
    WireLimits(1 << 12, 256, 6, 16, 64, _NAME, 0),
    "an actor asks for slots",
)
ASSIGNMENTS = Channel(
    "assignments", Assignments, "curriculum/assign", REPLY, CURRICULUM, (ACTOR,),
    # one SlotAssignment map (9 elements) per slot
    WireLimits(1 << 20, 16 * _SLOT_ASSIGNMENTS, 6, _SLOT_ASSIGNMENTS, 64, _NAME, 0),
    "the slots leased to the actor, with their levels",
)
CURRICULUM_STATE = Channel(
    "curriculum_state", CurriculumStateMsg, "curriculum/state", REPLY, CURRICULUM, (OBSERVER,),
    # one SlotState map (15 elements) per slot, an actor list
    WireLimits(1 << 25, 16 * _SLOTS, 6, _SLOTS, 256, _NAME, 0),
    "the curriculum's full state (its state file's content)",
)
CURRICULUM_SUMMARY = Channel(
    "curriculum_summary", CurriculumSummary, "curriculum/summary", PUT, CURRICULUM,
    (LEARNER, OBSERVER), WireLimits(1 << 16, 4096, 6, 256, 256, _NAME, 0),
    "levels and success per terrain, every 2 s and after changes",
)
PROGRESS = Channel(
    "progress", Progress, "progress", PUT, LEARNER, (OBSERVER,),
    # per-task rewards, the actors of the batch
    WireLimits(1 << 20, 1 << 14, 6, 2 * _ACTORS, 256, _NAME, 0),
    "one summary per learner iteration",
)
# fmt: on
CHANNELS: tuple[Channel, ...] = (
    ROLLOUT,
    OUTCOMES,
    WEIGHTS,
    WEIGHTS_LATEST,
    CONFIG,
    ASSIGN_REQUEST,
    ASSIGNMENTS,
    CURRICULUM_STATE,
    CURRICULUM_SUMMARY,
    PROGRESS,
)  # fmt: skip

ACTOR_TOKEN = Token(
    "alive/actor/*/*", ACTOR, (LEARNER, CURRICULUM, OBSERVER), "an actor: its id and session"
)
LEARNER_TOKEN = Token("alive/learner/*", LEARNER, _EVERYONE, "the learner: its session")
CURRICULUM_TOKEN = Token("alive/curriculum/*", CURRICULUM, _EVERYONE, "the curriculum service")
TOKENS: tuple[Token, ...] = (ACTOR_TOKEN, LEARNER_TOKEN, CURRICULUM_TOKEN)
ROLES: tuple[str, ...] = _EVERYONE


def _wire_limits() -> Mapping[str, WireLimits]:
    limits: dict[str, WireLimits] = {}
    for c in CHANNELS:
        if limits.setdefault(c.kind, c.limits) != c.limits:
            raise ValueError(f"channels of kind {c.kind!r} disagree on their wire limits")
    return MappingProxyType(limits)


WIRE_LIMITS: Mapping[str, WireLimits] = _wire_limits()


def _check_rows() -> None:
    for c in CHANNELS:
        if c.how not in (PUT, REPLY, QUERY) or {c.sender, *c.receivers} - set(ROLES):
            raise ValueError(f"channel {c.kind!r} on {c.key!r}: unknown how or role")
        if "*" in c.key and c.sender != ACTOR:
            raise ValueError(f"channel {c.kind!r}: only an actor's keys carry its id")
    for t in TOKENS:
        if not t.key.startswith(f"alive/{t.owner}/"):
            raise ValueError(f"token {t.key!r}: a token key is alive/<owner>/...")


_check_rows()


def own_keys() -> tuple[str, ...]:
    """The keys an actor sends on whose ``*`` is its own id (its rollouts, its outcomes and
    its token)."""
    keys = [c.key for c in CHANNELS if c.sender == ACTOR and "*" in c.key]
    return (*keys, *(t.key for t in TOKENS if t.owner == ACTOR))


def _size(n: int) -> str:
    """Bytes as the docs show them: 1 GiB, 32 MiB, 4 KiB (a cap of 1 GiB or more is
    ``cluster.max_message_bytes``'s)."""
    if n >= 1 << 30:
        return "`cluster.max_message_bytes`"
    unit, name = next((u, s) for u, s in ((1 << 20, "MiB"), (1 << 10, "KiB"), (1, "B")) if n >= u)
    return f"{n // unit} {name}"


def markdown_table() -> str:
    """The channel table as the docs show it (``docs/architecture.md``)."""
    rows = [
        "| key under `cts/<run>/` | kind | model | how | from | to | max bytes | what |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for c in CHANNELS:
        to = ", ".join(c.receivers)
        rows.append(
            f"| `{c.key}` | `{c.kind}` | `{c.model.__name__}` | {c.how} | {c.sender} | {to} "
            f"| {_size(c.limits.max_bytes)} | {c.what} |"
        )
    for t in TOKENS:
        to = ", ".join(t.watchers)
        rows.append(f"| `{t.key}` | token | | liveliness | {t.owner} | {to} | | {t.what} |")
    return "\n".join(rows) + "\n"


if __name__ == "__main__":
    print(markdown_table(), end="")
