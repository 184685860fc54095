"""The learner's inbox: which actor sessions may send, the chunks that passed their checks
waiting for the next batch, and the accounting the actors' pacing reads
(``services/actor/pacing.py``). No Zenoh here: the service feeds it from its handlers.

Thread-safe: Zenoh's threads admit chunks and report tokens, the learner's thread takes.
"""

from __future__ import annotations

import queue
import threading
from dataclasses import dataclass
from typing import Any

from common.actor_sessions import ActorSessions
from common.keys import Keys, is_wildcard
from common.messages import RolloutHeader


@dataclass
class Chunk:
    header: RolloutHeader
    arrays: dict[str, Any]  # name -> np.ndarray, already checked
    nbytes: int = 0  # the chunk's size on the wire


class RolloutInbox:
    """At most ``max_env_steps`` env-steps and ``max_bytes`` bytes of chunks wait; beyond,
    a chunk is refused (``queue_full``)."""

    def __init__(self, max_env_steps: int, max_bytes: int) -> None:
        self.max_env_steps, self.max_bytes = max_env_steps, max_bytes
        self._queue: queue.Queue[Chunk] = queue.Queue()
        self._lock = threading.Lock()
        self._sessions = ActorSessions()  # which process speaks for each actor id
        self.queued_steps = 0
        self.queued_bytes = 0
        self._received: dict[str, int] = {}  # actor -> number of its last chunk received
        self._queued_of: dict[str, int] = {}  # actor -> its chunks waiting in the queue
        self._gone: set[str] = set()  # actors whose token went away, until it is back

    # ------------------------------------------------------------------ senders
    def token_appeared(self, actor: str, session: str) -> int:
        """An actor's token showed up; returns how many sessions of the id are live."""
        with self._lock:
            self._gone.discard(actor)
            return self._sessions.appeared(actor, session)

    def token_went(self, actor: str, session: str) -> None:
        """An actor's token went away: if it was the id's own session, the id is forgotten
        (``forget``), gone for good unless another live session takes over."""
        with self._lock:
            first, others = self._sessions.went(actor, session)
            if first:  # in the same critical section: a new session may appear meanwhile
                self._forget(actor, gone=not others)

    def refused(self, key: str, h: RolloutHeader) -> str | None:
        """Why a chunk is not the actor's it claims to be: a wildcard key or another actor's
        (``wildcard_key``, ``actor_mismatch``), no live token of its session (``no_token``),
        a session that is not the id's first (``id_in_use``), or a number it sent before
        (``duplicate``); None if it is, and then its number is taken."""
        if is_wildcard(key):
            return "wildcard_key"
        if Keys.last_segment(key) != h.actor:
            return "actor_mismatch"
        with self._lock:
            if refused := self._sessions.refused(h.actor, h.session):
                return refused
            if h.chunk <= self._sessions.last(h.actor, h.session):
                return "duplicate"
            self._sessions.took(h.actor, h.session, h.chunk)
        return None

    def forget(self, actor: str, gone: bool = True) -> None:
        """An actor is gone: its chunk count leaves ``chunks_done``, and (``gone``) a chunk
        of it that arrives late does not bring it back until its token shows again (its
        chunks are used as usual). ``gone=False``: another live session of the id takes
        over, and its chunks count from its own numbers."""
        with self._lock:
            self._forget(actor, gone)

    def _forget(self, actor: str, gone: bool) -> None:
        if gone:
            self._gone.add(actor)
        self._received.pop(actor, None)
        if not self._queued_of.get(actor):
            self._queued_of.pop(actor, None)

    def is_gone(self, actor: str) -> bool:
        with self._lock:
            return actor in self._gone

    # ------------------------------------------------------------------ chunks
    def admit(self, chunk: Chunk, refused: str | None = None) -> str | None:
        """Queue a chunk that passed its checks, unless ``refused`` (a reason of the
        caller's, e.g. its version) or the inbox is full; returns the reason it was not
        queued (``refused``, ``queue_full``), else None. Either way the chunk counts as
        received for the actor's pacing, unless the actor is gone (``forget``)."""
        h = chunk.header
        steps = h.num_steps * h.num_envs
        with self._lock:
            if h.actor not in self._gone:
                self._received[h.actor] = h.chunk
            if refused:
                return refused
            if (
                self.queued_steps + steps > self.max_env_steps
                or self.queued_bytes + chunk.nbytes > self.max_bytes
            ):
                return "queue_full"
            self.queued_steps += steps
            self.queued_bytes += chunk.nbytes
            self._queued_of[h.actor] = self._queued_of.get(h.actor, 0) + 1
        self._queue.put(chunk)
        return None

    def take(self, timeout_s: float) -> Chunk | None:
        """The oldest queued chunk (None: none within ``timeout_s``); it no longer counts
        as queued, whatever the caller does with it."""
        try:
            chunk = self._queue.get(timeout=timeout_s)
        except queue.Empty:
            return None
        actor = chunk.header.actor
        with self._lock:
            self.queued_steps -= chunk.header.num_steps * chunk.header.num_envs
            self.queued_bytes -= chunk.nbytes
            self._queued_of[actor] -= 1
            if not self._queued_of[actor] and actor not in self._received:
                del self._queued_of[actor]  # a forgotten actor's last queued chunk
        return chunk

    def chunks_done(self) -> dict[str, int]:
        """Per actor, the chunk number up to which the learner is done with its chunks, as
        the actors' pacing counts them: its last chunk received less those still queued,
        so that every chunk still to arrive or waiting counts as in flight, and a dropped
        one does not."""
        with self._lock:
            return {a: n - self._queued_of.get(a, 0) for a, n in self._received.items()}

    def queued_of(self) -> dict[str, int]:
        """Per actor, its chunks waiting (a copy)."""
        with self._lock:
            return dict(self._queued_of)
