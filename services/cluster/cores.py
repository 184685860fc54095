"""How the local cluster shares one machine's cores among its torch processes."""

from __future__ import annotations


def thread_split(cores: int, actors: int, handoff: bool) -> tuple[int, int]:
    """Torch threads for (the learner, each actor) on one machine of ``cores`` cores.

    Hand-off (``max_policy_lag`` 0: actors wait while the learner updates): the learner
    and the actors, in turn, use every core. Overlapped: the learner and the actors work
    at once, so they get disjoint cores, half for the learner; more threads than cores
    make OpenMP threads wait on one another (``BENCHMARKS.md``)."""
    if handoff:
        return cores, max(1, cores // actors)
    learner = max(1, cores // 2)
    return learner, max(1, (cores - learner) // actors)
