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
    cts/<run>/alive/<role>/<id>             liveliness tokens (actor, learner, curriculum)
"""

from __future__ import annotations

import re

_NAME = re.compile(r"^[A-Za-z0-9_\-]+$")


class Keys:
    def __init__(self, run: str) -> None:
        if not _NAME.match(run):
            raise ValueError(f"run name {run!r}: use letters, digits, '_' and '-' only")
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
        self.actors_alive = f"{self.root}/alive/actor/*"

    def rollout(self, actor: str) -> str:
        return f"{self.root}/rollout/{_check(actor)}"

    def outcome(self, actor: str) -> str:
        return f"{self.root}/outcomes/{_check(actor)}"

    def alive(self, role: str, ident: str) -> str:
        return f"{self.root}/alive/{_check(role)}/{_check(ident)}"

    @staticmethod
    def last_chunk(key: str) -> str:
        """The last path element of a key (an actor id)."""
        return str(key).rsplit("/", 1)[-1]


def _check(name: str) -> str:
    if not _NAME.match(name):
        raise ValueError(f"{name!r}: use letters, digits, '_' and '-' only")
    return name
