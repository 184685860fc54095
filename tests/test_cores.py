"""How the local cluster shares a machine's cores among the learner and the actors."""

from __future__ import annotations

import pytest

from services.cluster.cores import thread_split


@pytest.mark.parametrize("cores", [1, 2, 8, 16])
@pytest.mark.parametrize("actors", [1, 2, 3])
def test_overlapped_services_get_disjoint_cores_when_there_are_enough(cores, actors) -> None:
    learner, actor = thread_split(cores, actors, handoff=False)
    assert learner >= 1 and actor >= 1
    if cores >= 1 + actors:
        assert learner + actors * actor <= cores
    assert learner >= cores // 2


@pytest.mark.parametrize("cores", [1, 2, 8])
@pytest.mark.parametrize("actors", [1, 2, 3])
def test_handoff_gives_the_learner_every_core_and_splits_them_among_actors(cores, actors) -> None:
    learner, actor = thread_split(cores, actors, handoff=True)
    assert learner == cores
    assert actor >= 1
    if cores >= actors:  # the actors share every core, none oversubscribed
        assert actors * actor <= cores < actors * (actor + 1)
