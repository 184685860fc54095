"""The local cluster with its core plan's disjoint cores against the same without them,
taking turns.

    python benchmarks/bench_pinning.py [--config configs/compact_cpu.yaml] [--actors 2]
        [--minutes 3] [--warmup 1] [--rounds 2]

Both sides run the main job (``python -m services.cluster``, mutual TLS) with the core
plan's torch threads (``services/cluster/cores.py``):
  (a) pinned: as the launcher runs it; when the learner and the actors work at once, the
      learner on the plan's first cores and the actors on the rest;
  (b) unpinned: the same, but once the learner has trained (and again after the warm-up)
      every thread of every service is allowed every CPU, so the kernel places them.
Each side: env-steps/s into the learner's updates (``learner_env_steps_total``) between the
end of ``--warmup`` minutes of training and ``--minutes`` later. The sides take turns over
``--rounds`` (ab, ba, ...); it prints each round and the median and range of the per-round
ratios pinned / unpinned. One CPU-heavy job at a time: the figures are wall-clock bound.
"""

from __future__ import annotations

import argparse
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench_cluster import free_port, scrape  # noqa: E402
from bench_time_shares import service_pids  # noqa: E402

from cts.config import load_config  # noqa: E402
from services.cluster.cores import core_plan  # noqa: E402

STEPS = "learner_env_steps_total"


def unpin(launcher: int) -> None:
    """Let every thread of the launcher's children run on every CPU of this process."""
    cpus = os.sched_getaffinity(0)
    for name, pid in service_pids(launcher).items():
        if name == "launcher":
            continue
        for task in Path(f"/proc/{pid}/task").glob("*"):
            try:
                os.sched_setaffinity(int(task.name), cpus)
            except OSError:  # the thread has ended
                pass


def run(config: str, actors: int, warmup_s: float, window_s: float, pinned: bool) -> float:
    port = free_port()
    with tempfile.TemporaryDirectory() as tmp:
        p = subprocess.Popen(
            [sys.executable, "-m", "services.cluster", "--config", config, "--actors",
             str(actors), "--run-dir", tmp, "--port", str(free_port()),
             "--metrics-base", str(port), "--evaluation-episodes", "0"],
            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )  # fmt: skip
        try:
            end = time.monotonic() + 600
            while not scrape(port, STEPS) > 0:
                if time.monotonic() > end or p.poll() is not None:
                    raise RuntimeError("the cluster trained no env-step within 10 min")
                time.sleep(1)
            if not pinned:
                unpin(p.pid)
            time.sleep(warmup_s)
            if not pinned:
                unpin(p.pid)  # threads made since (torch's team starts with the first update)
            t0, n0 = time.monotonic(), scrape(port, STEPS)
            time.sleep(window_s)
            return (scrape(port, STEPS) - n0) / (time.monotonic() - t0)
        finally:
            p.send_signal(signal.SIGINT)
            p.wait(120)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="configs/compact_cpu.yaml")
    ap.add_argument("--actors", type=int, default=2)
    ap.add_argument("--minutes", type=float, default=3.0, help="measured window per side")
    ap.add_argument("--warmup", type=float, default=1.0, help="minutes of training first")
    ap.add_argument("--rounds", type=int, default=2)
    args = ap.parse_args()
    cfg = load_config(args.config)
    plan = core_plan(sorted(os.sched_getaffinity(0)), args.actors,
                     cfg.cluster.max_policy_lag == 0)  # fmt: skip
    print(f"config {args.config}, {args.actors} actors, load average {os.getloadavg()[0]:.2f}; "
          f"{args.warmup:g} min warm-up, {args.minutes:g} min measured per side; "
          f"core plan {plan}")  # fmt: skip
    rates: dict[str, list[float]] = {"pinned": [], "unpinned": []}
    for r in range(args.rounds):
        order = list(rates) if r % 2 == 0 else list(reversed(rates))
        for side in order:
            rates[side].append(run(args.config, args.actors, args.warmup * 60,
                                   args.minutes * 60, side == "pinned"))  # fmt: skip
        print(f"round {r + 1} ({', '.join(order)}): pinned {rates['pinned'][-1]:,.0f}, "
              f"unpinned {rates['unpinned'][-1]:,.0f} env-steps/s", flush=True)  # fmt: skip
    ratios = [a / b for a, b in zip(rates["pinned"], rates["unpinned"], strict=True)]
    print(
        f"pinned {statistics.median(rates['pinned']):,.0f}, unpinned "
        f"{statistics.median(rates['unpinned']):,.0f} env-steps/s (medians); pinned / "
        f"unpinned {statistics.median(ratios):.2f} ({min(ratios):.2f}-{max(ratios):.2f})"
    )


if __name__ == "__main__":
    main()
