"""How the local cluster shares one machine's cores among its torch processes.

The same plan serves the launcher (``python -m services.cluster``: torch threads and CPU
affinity per process) and compose, as an override file with each service's threads and
cores:

    python -m services.cluster.cores --actors 4 [--config configs/compact_cpu.yaml] \
        [--cores 16] > deploy/compose/cores.yaml
    docker compose -f deploy/compose/compose.yaml -f deploy/compose/cores.yaml up --scale actor=4
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Sequence
from dataclasses import dataclass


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


@dataclass(frozen=True)
class CorePlan:
    """Torch threads and cores (CPU numbers; None: any) of the learner and of each actor."""

    learner_threads: int
    actor_threads: int
    learner_cpus: tuple[int, ...] | None
    actor_cpus: tuple[int, ...] | None


def core_plan(cpus: Sequence[int], actors: int, handoff: bool) -> CorePlan:
    """``thread_split``'s threads for the CPUs this machine lets us use (``cpus``, e.g.
    ``sorted(os.sched_getaffinity(0))``), and in the overlapped mode disjoint cores: the
    learner's first, the actors sharing the rest. The hand-off pins nothing: each side in
    turn uses every core. One core pins nothing either."""
    cpus = tuple(sorted(cpus))
    learner, actor = thread_split(len(cpus), actors, handoff)
    if handoff or len(cpus) < 2:
        return CorePlan(learner, actor, None, None)
    return CorePlan(learner, actor, cpus[:learner], cpus[learner:])


def cpuset(cpus: tuple[int, ...]) -> str:
    """Docker's ``cpuset`` text for CPU numbers: ``0``, ``1-3``, ``0,2``."""
    runs: list[list[int]] = []
    for c in sorted(cpus):
        if runs and c == runs[-1][-1] + 1:
            runs[-1].append(c)
        else:
            runs.append([c])
    return ",".join(str(r[0]) if len(r) == 1 else f"{r[0]}-{r[-1]}" for r in runs)


def compose_override(plan: CorePlan, header: str = "") -> str:
    """A compose file that gives the learner and the actors the plan's threads and cores
    (``CTS_THREADS`` and ``cpuset``; every actor replica shares the actors' cores)."""
    lines = [f"# {line}" for line in header.splitlines()] + ["services:"]
    for service, threads, cpus in (
        ("learner", plan.learner_threads, plan.learner_cpus),
        ("actor", plan.actor_threads, plan.actor_cpus),
    ):
        lines += [f"  {service}:", "    environment:", f'      CTS_THREADS: "{threads}"']
        if cpus is not None:
            lines.append(f'    cpuset: "{cpuset(cpus)}"')
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="The local cluster's core plan as a compose "
                                     "override (learner and actor threads and cores)")  # fmt: skip
    parser.add_argument("--actors", type=int, default=2, help="actors on this machine")
    parser.add_argument("--config", help="the run's config (its cluster.max_policy_lag)")
    parser.add_argument("--cores", type=int, help="another machine's core count (default: "
                        "the CPUs this process may use here)")  # fmt: skip
    args = parser.parse_args(argv)
    if args.actors < 1 or (args.cores is not None and args.cores < 1):
        parser.error("--actors and --cores must be at least 1")
    cpus = range(args.cores) if args.cores else sorted(os.sched_getaffinity(0))
    from cts.config import load_config, make_config

    cfg = load_config(args.config) if args.config else make_config()
    handoff = cfg.cluster.max_policy_lag == 0
    plan = core_plan(cpus, args.actors, handoff)
    made_by = f"python -m services.cluster.cores --actors {args.actors}"
    if args.cores:
        made_by += f" --cores {args.cores}"
    if args.config:
        made_by += f" --config {args.config}"
    mode = "hand-off" if handoff else "overlapped"
    header = (f"The local cluster's core plan (services/cluster/cores.py): {len(cpus)} cores, "
              f"{args.actors} actors, {mode}.\nMade by: {made_by}")  # fmt: skip
    print(compose_override(plan, header), end="")


if __name__ == "__main__":
    main()
