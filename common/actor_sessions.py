"""Which process speaks for an actor id: the live sessions of each id, from the actors'
liveliness tokens (``cts/<run>/alive/actor/<id>/<session>``), as the learner and the
curriculum service both check them.

The first live session of an id is the id's own; a second one (a process started with an
id in use, or a restart while a dead process's token lasts) is refused as ``id_in_use``
until the first goes. Each session's messages carry increasing numbers (chunks, episodes);
``last`` keeps the highest taken, so that a replay is told from a new message.
"""

from __future__ import annotations


class ActorSessions:
    """Live sessions per actor id, oldest first, and the last number each sent. Not
    thread-safe: the caller holds its lock."""

    def __init__(self) -> None:
        self._live: dict[str, list[str]] = {}
        self._last: dict[tuple[str, str], int] = {}

    def appeared(self, actor: str, session: str) -> int:
        """A token showed up; returns how many sessions of ``actor`` are live."""
        live = self._live.setdefault(actor, [])
        if session not in live:
            live.append(session)
        return len(live)

    def went(self, actor: str, session: str) -> tuple[bool, bool]:
        """A token went away: (it was the id's own session, other sessions are left)."""
        live = self._live.get(actor, [])
        first = bool(live) and live[0] == session
        if session in live:
            live.remove(session)
        if not live:
            self._live.pop(actor, None)
        self._last.pop((actor, session), None)
        return first, bool(live)

    def refused(self, actor: str, session: str) -> str | None:
        """Why ``session`` may not speak for ``actor``: no live token (``no_token``), or not
        the id's first live session (``id_in_use``); None if it may."""
        live = self._live.get(actor, [])
        if session not in live:
            return "no_token"
        return None if live[0] == session else "id_in_use"

    def last(self, actor: str, session: str) -> int:
        """The highest number taken from this session (-1: none yet)."""
        return self._last.get((actor, session), -1)

    def took(self, actor: str, session: str, number: int) -> None:
        """Record ``number`` as taken from this session (kept while its token lives)."""
        self._last[(actor, session)] = max(number, self.last(actor, session))
