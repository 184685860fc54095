"""Throughput of the Slurm job against the same cluster as processes, taking turns.

    python benchmarks/bench_slurm.py [--config configs/compact_cpu.yaml] [--actors 2]
        [--minutes 3] [--warmup 1] [--rounds 2]

Sides: (p) the processes, as ``./scripts/cluster`` runs them (``python -m
services.cluster``: torch threads and, in the overlapped mode, disjoint cores by the core
plan); (s) ``deploy/slurm/train.sbatch`` on a one-node Slurm (``deploy/slurm/one_node.py``,
started once for the run in a temporary folder) with ``--ntasks`` = actors + 1 and
``--cpus-per-task=1``: each step's torch threads are its task's cores, and the one-node
cluster binds no cores (``task/none``). Both on mutual TLS. Each side: env-steps/s into the
learner's updates (``learner_env_steps_total``, from the learner's endpoint) between the
end of ``--warmup`` minutes of training and ``--minutes`` later, and the seconds from the
start command (the launcher; ``sbatch``) to the learner's first iteration. The sides take
turns over ``--rounds`` (ps, sp, ...); it prints each round and the median and range of the
ratios Slurm / processes. Needs root and Debian's ``slurm-wlm`` and ``munge``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "deploy" / "slurm"))

from bench_cluster import free_port, scrape  # noqa: E402
from bench_compose import STEPS, measure, run_processes  # noqa: E402
from one_node import OneNodeSlurm  # noqa: E402


def run_slurm(slurm: OneNodeSlurm, config: str, actors: int, warmup_s: float, window_s: float
              ) -> tuple[float, float]:  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        run_dir = Path(tmp) / "run"
        env = dict(slurm.env, CTS_PROJECT=str(ROOT), CTS_PYTHON=sys.executable,
                   CTS_CONFIG=str(ROOT / config), CTS_RUN_DIR=str(run_dir),
                   CTS_ROUTER_PORT=str(free_port()))  # fmt: skip
        t0 = time.monotonic()
        p = subprocess.run(
            ["sbatch", "--parsable", f"--output={tmp}/slurm-%j.out", f"--ntasks={actors + 1}",
             "--cpus-per-task=1", str(ROOT / "deploy" / "slurm" / "train.sbatch")],
            env=env, cwd=ROOT, capture_output=True, text=True, check=True,
        )  # fmt: skip
        job = p.stdout.strip().split(";")[0]
        learner = run_dir / "slurm" / "targets" / f"{job}-learner.json"

        def steps() -> float:
            """The learner's counter, from the endpoint its discovery file names."""
            try:
                [group] = json.loads(learner.read_text())
            except (OSError, ValueError):
                return float("nan")
            return scrape(int(group["targets"][0].rsplit(":", 1)[1]), STEPS)

        try:
            return measure(steps, t0, warmup_s, window_s)
        finally:
            slurm.run("scancel", job, check=False)
            end = time.monotonic() + 120
            while time.monotonic() < end and slurm.run("squeue", "-h", "-j", job,
                                                       check=False).stdout.strip():  # fmt: skip
                time.sleep(1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="configs/compact_cpu.yaml")
    ap.add_argument("--actors", type=int, default=2)
    ap.add_argument("--minutes", type=float, default=3.0, help="measured window per side")
    ap.add_argument("--warmup", type=float, default=1.0, help="minutes of training first")
    ap.add_argument("--rounds", type=int, default=2)
    args = ap.parse_args()
    warmup, window = args.warmup * 60, args.minutes * 60
    print(f"config {args.config}, {args.actors} actors, {os.cpu_count()} cores, load average "
          f"{os.getloadavg()[0]:.2f}; {args.warmup:g} min warm-up, {args.minutes:g} min "
          f"measured per side, {args.rounds} rounds")  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        slurm = OneNodeSlurm(Path(tmp) / "slurm", cpus=max(8, args.actors + 1)).start()
        try:
            sides = {
                "processes": lambda: run_processes(args.config, args.actors, warmup, window),
                "slurm job": lambda: run_slurm(slurm, args.config, args.actors, warmup, window),
            }
            runs: dict[str, list[tuple[float, float]]] = {name: [] for name in sides}
            for r in range(args.rounds):
                order = list(sides) if r % 2 == 0 else list(reversed(sides))
                for name in order:
                    runs[name].append(sides[name]())
                print(f"round {r + 1} ({', '.join(order)}): " + "; ".join(
                    f"{n} {runs[n][-1][0]:,.0f} env-steps/s, first iteration after "
                    f"{runs[n][-1][1]:.0f} s" for n in sides), flush=True)  # fmt: skip
        finally:
            slurm.stop()
    procs = [rate for rate, _ in runs["processes"]]
    for name, got in runs.items():
        rates = [rate for rate, _ in got]
        ratios = [x / p for x, p in zip(rates, procs, strict=True)]
        firsts = [f for _, f in got]
        print(f"{name:10s} {statistics.median(rates):8,.0f} env-steps/s (median)  / processes: "
              f"{statistics.median(ratios):.2f} ({min(ratios):.2f}-{max(ratios):.2f}); start "
              f"to first iteration {statistics.median(firsts):.0f} s "
              f"({min(firsts):.0f}-{max(firsts):.0f})")  # fmt: skip


if __name__ == "__main__":
    main()
