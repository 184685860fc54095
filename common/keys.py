"""Zenoh key expressions. Everything of a run lives under ``cts/<run>/`` so that several runs
can share one router.

    cts/<run>/config                        queryable (learner): the run's config
    cts/<run>/weights                       pub (learner): new policy weights, versioned
    cts/<run>/weights/latest                queryable (learner): the latest weights
    cts/<run>/progress                      pub (learner): one summary per iteration
    cts/<run>/rollout/<actor>               pub (actor): rollout chunks
    cts/<run>/outcomes/<actor>              pub (actor): finished episodes
    cts/<run>/curriculum/assign             queryable (curriculum): slots for an actor
    cts/<run>/curriculum/state              queryable (curriculum): the full state
    cts/<run>/curriculum/summary            pub (curriculum): levels per terrain
    cts/<run>/alive/actor/<id>/<session>    liveliness token of an actor
    cts/<run>/alive/learner/<session>       ... of the learner
    cts/<run>/alive/curriculum/<session>    ... of the curriculum service

A session id is random (``Service.session_id``), made anew at every start: a token names
the very process behind it, and what a service sends carries its session id, so that the
others can tell a restart from a replay and refuse what no live token backs.
"""

from __future__ import annotations

import re

ID_PATTERN = r"^[A-Za-z0-9_\-]{1,64}$"  # run names and actor ids, everywhere
SESSION_PATTERN = r"^[0-9a-f]{16}$"  # a service's session id (``Service.session_id``)
_NAME = re.compile(ID_PATTERN)


class Keys:
    def __init__(self, run: str) -> None:
        if not _NAME.match(run):
            raise ValueError(f"run name {run[:80]!r}: use 1 to 64 letters, digits, '_' and '-'")
        self.root = f"cts/{run}"
        self.config = f"{self.root}/config"
        self.weights = f"{self.root}/weights"
        self.weights_latest = f"{self.root}/weights/latest"
        self.progress = f"{self.root}/progress"
        self.rollouts = f"{self.root}/rollout/*"
        self.outcomes = f"{self.root}/outcomes/*"
        self.assign = f"{self.root}/curriculum/assign"
        self.curriculum_state = f"{self.root}/curriculum/state"
        self.curriculum_summary = f"{self.root}/curriculum/summary"
        self.actors_alive = f"{self.root}/alive/actor/*/*"
        self.learners_alive = f"{self.root}/alive/learner/*"
        self.curricula_alive = f"{self.root}/alive/curriculum/*"

    def rollout(self, actor: str) -> str:
        return f"{self.root}/rollout/{_check(actor)}"

    def outcome(self, actor: str) -> str:
        return f"{self.root}/outcomes/{_check(actor)}"

    def alive(self, role: str, *parts: str) -> str:
        """The token key of a ``role`` instance: ``alive/<role>/<parts...>``."""
        return "/".join([f"{self.root}/alive/{_check(role)}", *map(_check, parts)])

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


def _check(name: str) -> str:
    if not _NAME.match(name):
        raise ValueError(f"{name[:80]!r}: use 1 to 64 letters, digits, '_' and '-'")
    return name
