"""How the local cluster shares a machine's cores among the learner and the actors."""

from __future__ import annotations

import pytest
import yaml

from services.cluster.cores import core_plan, cpuset, main, thread_split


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


@pytest.mark.parametrize("cores", [2, 3, 8, 16])
@pytest.mark.parametrize("actors", [1, 2, 5])
def test_overlapped_plan_pins_the_learner_and_the_actors_to_disjoint_cores(cores, actors) -> None:
    cpus = [2 * c + 1 for c in range(cores)]  # the CPUs this process may use: any numbers
    plan = core_plan(cpus, actors, handoff=False)
    assert (plan.learner_threads, plan.actor_threads) == thread_split(cores, actors, False)
    assert set(plan.learner_cpus).isdisjoint(plan.actor_cpus)
    assert sorted(plan.learner_cpus + plan.actor_cpus) == cpus
    assert len(plan.learner_cpus) == plan.learner_threads  # one thread per pinned core


def test_handoff_and_one_core_pin_nothing() -> None:
    assert core_plan(range(8), 2, handoff=True).learner_cpus is None
    assert core_plan([3], 2, handoff=False).actor_cpus is None


def test_cpuset_text_is_dockers() -> None:
    assert cpuset((0,)) == "0"
    assert cpuset((3, 1, 2)) == "1-3"
    assert cpuset((0, 2, 3, 5)) == "0,2-3,5"


def test_the_compose_override_carries_the_plan(capsys) -> None:
    main(["--actors", "2", "--cores", "4"])  # the default config: overlapped
    override = yaml.safe_load(capsys.readouterr().out)
    learner, actor = override["services"]["learner"], override["services"]["actor"]
    assert learner == {"environment": {"CTS_THREADS": "2"}, "cpuset": "0-1"}
    assert actor == {"environment": {"CTS_THREADS": "1"}, "cpuset": "2-3"}


def test_the_launcher_pins_a_service_to_its_cores(tmp_path) -> None:
    import argparse
    import os

    from services.cluster.__main__ import Cluster

    args = argparse.Namespace(config=None, run_dir=tmp_path, credentials=None, insecure=True,
                              port=1, actors=1)  # fmt: skip
    cluster = Cluster(args)
    cpu = max(os.sched_getaffinity(0))
    cluster._spawn("sleeper", "timeit", "-n", "1", "import time; time.sleep(30)", cpus=(cpu,))
    cluster._spawn("free", "timeit", "-n", "1", "import time; time.sleep(30)")
    try:
        assert os.sched_getaffinity(cluster.procs["sleeper"].pid) == {cpu}
        assert os.sched_getaffinity(cluster.procs["free"].pid) == os.sched_getaffinity(0)
    finally:
        for p in cluster.procs.values():
            p.kill()
            p.wait()
