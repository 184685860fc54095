"""Zenoh key expressions. Everything of a run lives under ``cts/<run>/`` so that several runs
can share one router; the keys below it are the channel table's (``common/channels.py``,
listed in ``docs/architecture.md``).

A session id is random (``Service.session_id``), made anew at every start: a token names
the very process behind it, and what a service sends carries its session id, so that the
others can tell a restart from a replay and refuse what no live token backs.
"""

from __future__ import annotations

from common import channels as ch
from common.ids import check_id


class Keys:
    """The keys of one run: ``cts/<run>/`` and each channel's and token's key below it."""

    def __init__(self, run: str) -> None:
        self.root = f"cts/{check_id(run, 'run name')}"
        self.config = self._key(ch.CONFIG.key)
        self.weights = self._key(ch.WEIGHTS.key)
        self.weights_latest = self._key(ch.WEIGHTS_LATEST.key)
        self.progress = self._key(ch.PROGRESS.key)
        self.rollouts = self._key(ch.ROLLOUT.key)
        self.outcomes = self._key(ch.OUTCOMES.key)
        self.assign = self._key(ch.ASSIGN_REQUEST.key)
        self.curriculum_state = self._key(ch.CURRICULUM_STATE.key)
        self.curriculum_summary = self._key(ch.CURRICULUM_SUMMARY.key)
        self.actors_alive = self._key(ch.ACTOR_TOKEN.key)
        self.learners_alive = self._key(ch.LEARNER_TOKEN.key)
        self.curricula_alive = self._key(ch.CURRICULUM_TOKEN.key)

    def _key(self, key: str) -> str:
        return f"{self.root}/{key}"

    def rollout(self, actor: str) -> str:
        return self._key(ch.ROLLOUT.key.replace("*", check_id(actor, "actor id")))

    def outcome(self, actor: str) -> str:
        return self._key(ch.OUTCOMES.key.replace("*", check_id(actor, "actor id")))

    def alive(self, role: str, *parts: str) -> str:
        """The token key of a ``role`` instance: ``alive/<role>/<parts...>``."""
        return "/".join([self._key(f"alive/{check_id(role)}"), *map(check_id, parts)])

    @staticmethod
    def actor_token(key: str) -> tuple[str, str]:
        """(actor id, session id) of an actor's token key."""
        actor, session = str(key).rsplit("/", 2)[-2:]
        return actor, session

    @staticmethod
    def last_segment(key: str) -> str:
        """The last segment of a key (an actor id, a session id)."""
        return str(key).rsplit("/", 1)[-1]


def is_wildcard(key: str) -> bool:
    """Whether a key expression has a wildcard chunk (``*``, ``**``, ``$*``): a put or a
    token on one names no single actor, and the services refuse it (``wildcard_key``)."""
    return "*" in str(key)
