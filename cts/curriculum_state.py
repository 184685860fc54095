"""The curriculum's state: a pool of global env slots and per-task episode counters.

A *slot* is one env of one actor, named by a global id the curriculum owns. It carries an
assignment (task, level, group) and, while an actor uses it, that actor's lease. A released
slot of the configured layout (ids below ``cluster.pool_slots``, default all of
``max_slots``) goes back to the pool with its level, so the curriculum's progress survives
actors coming and going. A released slot beyond the layout starts afresh, and free slots at
the end of the pool that are beyond the layout or never ran an episode go away: after
leases that were never used (a runaway or hostile actor) the pool returns to its size. The
level figures and the free-slot count leave such leftovers out: they count the leased
slots and the free ones of the layout that ran.

Quotas: an actor leases at most ``env.num_envs`` slots (what an actor of the run runs) and
at most ``cluster.max_actors`` actor ids hold slots at once; the pool never grows beyond
``cluster.max_slots``. A lease beyond one is refused (``LeaseError`` naming its reason).

Slot layout (which task and group a new slot gets): with the student fraction
``f = student_fraction`` (as an exact fraction) slot ``i`` is a student slot iff
``floor((i + 1) f) > floor(i f)``, so the first ``n`` slots hold exactly ``floor(n f)``
students for every ``n``, spread evenly. Tasks cycle *within each group*: the ``m``-th
teacher slot and the ``m``-th student slot both get ``tasks[m % len(tasks)]``. Every
prefix of the pool therefore has the exact group proportion, and each group covers the
tasks within one slot of evenly; cycling tasks over the raw slot id instead would put all
students on one task whenever the two periods line up (``f = 1/6`` with six tasks).
A new slot starts at level 0, or at a level drawn from ``0..trainer.max_initial_level``
by a generator seeded with ``(seed, slot id)`` (so the same slot always gets the same).

Leases and restarts: ``to_dict``/``save`` keep levels, counters *and* leases.
``from_dict``/``load`` (a restart) restore every lease as *unconfirmed*; the service
confirms an actor's leases when its liveliness token shows up (liveliness history), when it
asks for slots or when its outcomes arrive, and releases the leases still unconfirmed after
a grace period. A restarted curriculum therefore hands a re-requesting actor the very slots
it had, and a dead actor's slots return to the pool. Released slots remember their last
holder, and ``lease`` prefers an actor's own former slots, so an actor that comes back
after its lease was released usually gets its old slots again too.

The state file: ``save`` replaces it atomically and durably and keeps the file it replaces
as ``<name>.prev``; ``restore`` (a service's start) falls back to that copy when the file is
not a valid state, moves each bad file aside and never raises on one.
"""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import ValidationError

from common.atomic_file import previous_path, save_json_atomic
from common.curriculum_rule import is_allowed
from common.messages import (
    STATE_FORMAT,
    CurriculumStateMsg,
    CurriculumSummary,
    Outcome,
    Outcomes,
    SlotAssignment,
    SlotState,
    TaskCounters,
)
from common.tasks import NUM_LEVELS, STUDENT, TEACHER, TRAIN_TASKS
from cts.config import RunConfig

log = logging.getLogger(__name__)

MAX_STATE_BYTES = 256 << 20  # a larger state file is refused unread


# reasons an outcome is ignored (counted in ``CurriculumState.ignored``)
UNKNOWN_SLOT, NOT_LEASED, STALE, CONTRADICTORY, FORBIDDEN = (
    "unknown_slot", "not_leased", "stale_assignment", "contradictory", "forbidden_level",
)  # fmt: skip


class StateError(ValueError):
    """A state file or state dict is not a valid curriculum state."""


class LeaseError(RuntimeError):
    """A lease the quotas refuse; ``reason`` is the drop label: ``pool_full``,
    ``too_many_slots`` or ``too_many_actors``."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


# ---------------------------------------------------------------------- the state
@dataclass
class Slot:
    slot: int
    task: int
    level: int
    group: int
    actor: str | None = None
    last_actor: str | None = None
    ran: bool = False  # an episode of it was recorded

    def assignment(self) -> SlotAssignment:
        return SlotAssignment(slot=self.slot, task=self.task, level=self.level, group=self.group)


def slot_layout(i: int, tasks: tuple[int, ...], student_fraction: Fraction) -> tuple[int, int]:
    """(task, group) of slot ``i``: see the module docstring."""
    p, q = student_fraction.numerator, student_fraction.denominator
    students_before = i * p // q
    student = (i + 1) * p // q > students_before
    rank = students_before if student else i - students_before  # index within its group
    return tasks[rank % len(tasks)], STUDENT if student else TEACHER


class CurriculumState:
    """Slots, leases and counters. Not thread-safe: the service holds a lock around it."""

    def __init__(self, cfg: RunConfig, max_slots: int | None = None) -> None:
        """An empty pool that never grows beyond ``max_slots`` (default
        ``cfg.cluster.max_slots``, a guard against runaway requests)."""
        self.run = cfg.name
        self.tasks = tuple(TRAIN_TASKS.index(t) for t in cfg.trainer.tasks)
        self.student_fraction = Fraction(cfg.student_fraction).limit_denominator(1_000_000)
        self.max_initial_level = cfg.trainer.max_initial_level
        self.seed = cfg.seed
        self.max_slots = cfg.cluster.max_slots if max_slots is None else max_slots
        self.pool_slots = cfg.cluster.pool_slots or self.max_slots
        self.max_actors = cfg.cluster.max_actors
        self.max_per_actor = cfg.env.num_envs
        self.slots: list[Slot] = []
        self.counters: dict[int, TaskCounters] = {}
        self.ignored: dict[str, int] = {}
        self.resyncs = 0  # outcomes whose level was not the slot's (see ``apply``)
        self.unconfirmed: set[str] = set()

    # ------------------------------------------------------------------ leases
    def _initial_level(self, i: int) -> int:
        if self.max_initial_level == 0:
            return 0
        rng = np.random.default_rng([self.seed % 2**32, i])
        return int(rng.integers(0, self.max_initial_level + 1))

    def _new_slot(self) -> Slot:
        i = len(self.slots)
        task, group = slot_layout(i, self.tasks, self.student_fraction)
        slot = Slot(slot=i, task=task, level=self._initial_level(i), group=group)
        self.slots.append(slot)
        return slot

    def _free(self, slot: Slot) -> None:
        """End a slot's lease: beyond the layout it starts afresh (then ``_trim``)."""
        slot.actor = None
        if slot.slot >= self.pool_slots:
            slot.level, slot.ran, slot.last_actor = self._initial_level(slot.slot), False, None

    def _trim(self) -> None:
        """Drop the free slots at the end of the pool that beyond the layout or unrun hold
        nothing worth keeping."""
        while self.slots and self._leftover(self.slots[-1]):
            self.slots.pop()

    def _leftover(self, s: Slot) -> bool:
        return s.actor is None and (s.slot >= self.pool_slots or not s.ran)

    def counted(self) -> list[Slot]:
        """The slots the level figures count: the leased ones, and the free ones that are
        neither beyond the layout nor unrun (a lease never used counts only while held)."""
        return [s for s in self.slots if not self._leftover(s)]

    def leased_to(self, actor: str) -> list[Slot]:
        return [s for s in self.slots if s.actor == actor]

    def lease(self, actor: str, n: int) -> list[SlotAssignment]:
        """``n`` slots for ``actor``, sorted by slot id. Its current slots come first (so a
        repeated request returns the same slots; a smaller request keeps the lowest ids and
        releases the rest), then free slots (its own former slots first, then the lowest
        ids, each with its level), then new slots. Confirms the actor's leases."""
        if n < 1:
            raise ValueError(f"num_slots must be positive, got {n}")
        if n > self.max_per_actor:
            raise LeaseError("too_many_slots", f"{n} slots > {self.max_per_actor} per actor")
        mine = self.leased_to(actor)
        if not mine:
            holders = {s.actor for s in self.slots if s.actor is not None}
            if len(holders) >= self.max_actors:
                raise LeaseError("too_many_actors", f"{len(holders)} actors hold slots already")
        self.unconfirmed.discard(actor)
        if len(mine) >= n:
            for s in mine[n:]:
                self._free(s)
            self._trim()
            return [s.assignment() for s in mine[:n]]
        need = n - len(mine)
        free = sorted(
            (s for s in self.slots if s.actor is None),
            key=lambda s: (s.last_actor != actor, s.slot),
        )[:need]
        new = need - len(free)
        if len(self.slots) + new > self.max_slots:
            detail = f"{len(self.slots)} slots + {new} new > limit {self.max_slots}"
            raise LeaseError("pool_full", detail)
        taken = free + [self._new_slot() for _ in range(new)]
        for s in taken:
            s.actor = s.last_actor = actor
        return [s.assignment() for s in sorted(mine + taken, key=lambda s: s.slot)]

    def release(self, actor: str) -> list[int]:
        """Return ``actor``'s slots to the pool (levels kept); their ids."""
        self.unconfirmed.discard(actor)
        ids = []
        for s in self.leased_to(actor):
            self._free(s)
            ids.append(s.slot)
        self._trim()
        return ids

    def confirm(self, actor: str) -> bool:
        """Mark a restored lease as confirmed (the actor is alive); True if it was pending."""
        if actor in self.unconfirmed:
            self.unconfirmed.discard(actor)
            return True
        return False

    def release_unconfirmed(self) -> dict[str, list[int]]:
        """Release every lease still unconfirmed; {actor: released slot ids}."""
        return {a: self.release(a) for a in sorted(self.unconfirmed)}

    # ------------------------------------------------------------------ outcomes
    def _why_ignored(self, actor: str, o: Outcome) -> str | None:
        if o.slot >= len(self.slots):
            return UNKNOWN_SLOT
        s = self.slots[o.slot]
        if s.actor != actor:
            return NOT_LEASED
        if (s.task, s.group) != (o.task, o.group):
            return STALE
        if o.success and o.failure:
            return CONTRADICTORY
        if not is_allowed(o.level, o.next_level, o.success, o.failure):
            return FORBIDDEN
        return None

    def apply(self, outcomes: Outcomes) -> int:
        """Record the outcomes of slots leased to the sending actor: count each result and
        set the slot's level to the outcome's ``next_level``, which the actor drew by the
        curriculum rule and already runs. Outcomes of a slot the sender does not hold, with
        another task or group than the slot's, or with a transition the rule cannot make
        are counted in ``ignored`` (by reason) and change nothing. An outcome's ``level``
        may differ from the slot's: the lease holder runs the slot, so its level is taken
        (counted in ``resyncs``); this happens when a restarted service's state file is
        older than the actor's last outcomes. Returns the number of outcomes recorded."""
        recorded = 0
        for o in outcomes.outcomes:
            reason = self._why_ignored(outcomes.actor, o)
            if reason is not None:
                self.ignored[reason] = self.ignored.get(reason, 0) + 1
                continue
            recorded += 1
            s = self.slots[o.slot]
            c = self.counters.setdefault(s.task, TaskCounters())
            c.episodes += 1
            c.successes += int(o.success)
            c.failures += int(o.failure)
            self.resyncs += int(o.level != s.level)
            s.level = o.next_level
            s.ran = True
        if recorded:
            self.unconfirmed.discard(outcomes.actor)
        return recorded

    # ------------------------------------------------------------------ views
    def task_ids(self) -> list[int]:
        """The configured tasks plus any task a (restored) slot carries, in id order."""
        return sorted(set(self.tasks) | {s.task for s in self.slots})

    def level_counts(self) -> dict[int, list[int]]:
        """Per task, the counted slots (``counted``) at each level."""
        counts = {t: [0] * NUM_LEVELS for t in self.task_ids()}
        for s in self.counted():
            counts[s.task][s.level] += 1
        return counts

    def level_counts_text(self) -> str:
        """Slots per level by terrain, one line: ``flat 3/1/0/0/0/0, stairs_up ...``."""
        return ", ".join(f"{TRAIN_TASKS[t]} {'/'.join(map(str, c))}"
                         for t, c in self.level_counts().items())  # fmt: skip

    def summary(self) -> CurriculumSummary:
        counts = self.level_counts()
        mean, rate, episodes = {}, {}, {}
        for t, c in counts.items():
            name = TRAIN_TASKS[t]
            n = sum(c)
            mean[name] = sum(lv * k for lv, k in enumerate(c)) / n if n else 0.0
            tc = self.counters.get(t, TaskCounters())
            rate[name] = tc.successes / tc.episodes if tc.episodes else 0.0
            episodes[name] = tc.episodes
        counted = self.counted()
        leased = sum(s.actor is not None for s in counted)
        return CurriculumSummary(
            mean_level=mean,
            level_counts={TRAIN_TASKS[t]: c for t, c in counts.items()},
            success_rate=rate,
            episodes=episodes,
            free_slots=len(counted) - leased,  # the level figures' slots: leftovers aside
            leased_slots=leased,
        )

    # ------------------------------------------------------------------ persistence
    def to_msg(self) -> CurriculumStateMsg:
        return CurriculumStateMsg(
            run=self.run,
            slots=[
                SlotState(
                    slot=s.slot,
                    task=s.task,
                    level=s.level,
                    group=s.group,
                    actor=s.actor,
                    last_actor=s.last_actor,
                    ran=s.ran,
                )
                for s in self.slots
            ],
            counters={TRAIN_TASKS[t]: c.model_copy() for t, c in sorted(self.counters.items())},
            ignored=dict(sorted(self.ignored.items())),
            unconfirmed=sorted(self.unconfirmed),
        )

    def to_dict(self) -> dict[str, Any]:
        return self.to_msg().model_dump(mode="json")

    @classmethod
    def from_dict(cls, data: Any, cfg: RunConfig, max_slots: int | None = None) -> CurriculumState:
        """The state in ``data`` (``to_dict``'s output); new slots follow ``cfg``. Every
        restored lease is unconfirmed (see the module docstring). The pool limit is
        ``max_slots`` (default ``cfg.cluster.max_slots``), or the slots restored if more."""
        try:
            msg = CurriculumStateMsg.model_validate(data)
        except ValidationError as err:
            raise StateError(f"invalid curriculum state: {err}") from None
        if msg.format != STATE_FORMAT:
            raise StateError(f"state format {msg.format}, expected {STATE_FORMAT}")
        if [s.slot for s in msg.slots] != list(range(len(msg.slots))):
            raise StateError("slot ids must be 0, 1, ... in order")
        unknown = set(msg.counters) - set(TRAIN_TASKS)
        if unknown:
            raise StateError(f"counters for unknown tasks {sorted(unknown)}")
        limit = cfg.cluster.max_slots if max_slots is None else max_slots
        state = cls(cfg, max_slots=max(limit, len(msg.slots)))
        state.slots = [
            Slot(s.slot, s.task, s.level, s.group, s.actor, s.last_actor, s.ran) for s in msg.slots
        ]
        state.counters = {TRAIN_TASKS.index(k): v.model_copy() for k, v in msg.counters.items()}
        state.ignored = dict(msg.ignored)
        state.unconfirmed = {s.actor for s in state.slots if s.actor is not None}
        return state

    def save(self, path: str | Path) -> None:
        """Write the state as JSON atomically, the file replaced kept as ``.prev``
        (``save_json_atomic``); raises ``WriteError``."""
        save_json_atomic(self.to_dict(), path)

    @classmethod
    def load(
        cls, path: str | Path, cfg: RunConfig, max_slots: int | None = None
    ) -> CurriculumState:
        """The state in the file ``path``; raises ``StateError`` if it is not a valid state
        (``OSError`` if it cannot be read)."""
        path = Path(path)
        try:
            data = json.loads(_read_capped(path))
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise StateError(f"{path}: not JSON: {err}") from None
        except RecursionError:
            raise StateError(f"{path}: JSON nested too deeply") from None
        try:
            return cls.from_dict(data, cfg, max_slots)
        except StateError as err:
            raise StateError(f"{path}: {err}") from None

    @classmethod
    def restore(cls, path: str | Path, cfg: RunConfig) -> tuple[CurriculumState, str]:
        """The state saved at ``path``, else at its ``.prev`` copy, else a fresh one; never
        raises on a corrupt file: one that is not a valid state (not JSON, nested too
        deeply, too large, of another shape) is moved aside (``<name>.corrupt-<time>``) with
        an error logged. A file that cannot be read at all (permissions, an I/O error)
        raises ``OSError``: it may be good, and is left where it is. Also returns what was
        restored, in words, for the log."""
        path = Path(path)
        notes: list[str] = []
        for candidate in (path, previous_path(path)):
            try:
                state = cls.load(candidate, cfg)
            except FileNotFoundError:
                continue
            except (StateError, ValueError, MemoryError) as err:  # a corrupt file
                notes.append(f"{candidate} was corrupt ({_short(err)})")
                _move_aside(candidate, err)
                continue
            if candidate != path and not notes:
                notes.append(f"no state file at {path}")
            slots, actors = len(state.slots), len(state.unconfirmed)
            notes.append(f"restored {slots} slots (leases of {actors} actors) from {candidate}")
            return state, "; ".join(notes)
        return cls(cfg), "; ".join(notes or [f"no state file at {path}"]) + ": starting fresh"


def _read_capped(path: Path) -> bytes:
    """The bytes of ``path``; ``StateError`` if it is larger than ``MAX_STATE_BYTES``."""
    too_large = StateError(f"{path}: larger than {MAX_STATE_BYTES} bytes")
    with open(path, "rb") as f:
        if os.fstat(f.fileno()).st_size > MAX_STATE_BYTES:
            raise too_large
        data = f.read(MAX_STATE_BYTES + 1)  # the file may have grown since
    if len(data) > MAX_STATE_BYTES:
        raise too_large
    return data


def _short(err: BaseException, most: int = 300) -> str:
    text = f"{type(err).__name__}: {err}"
    return text if len(text) <= most else text[:most] + "..."


def _move_aside(path: Path, err: BaseException) -> None:
    """Rename a bad state file to ``<name>.corrupt-<YYYYmmdd-HHMMSS>`` (a free name)."""
    stem = f"{path.name}.corrupt-{time.strftime('%Y%m%d-%H%M%S')}"
    aside, n = path.with_name(stem), 0
    while aside.exists():
        n += 1
        aside = path.with_name(f"{stem}-{n}")
    try:
        path.replace(aside)
    except OSError as move_err:
        log.error(
            "curriculum state %s is not usable (%s); not moved: %s", path, _short(err), move_err
        )
        return
    log.error("curriculum state %s is not usable (%s); moved to %s", path, _short(err), aside)
