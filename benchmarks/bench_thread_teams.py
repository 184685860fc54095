"""Why the services' message handlers never run torch ops: the update's time with torch
kept on the main thread, against the same after one torch op on a second thread, in turns.

    python benchmarks/bench_thread_teams.py [--envs 64] [--steps 24] [--repeats 4] [--rounds 3]

Each side runs in its own process with torch's default threads (one per core), on the same
random T x N batch at the paper's network sizes (``bench_learner._make_batch``):
  (a) main thread only: ``CTSPPO.update`` as the learner runs it today;
  (b) second thread: before the timed updates, a long-lived second thread (as a Zenoh
      handler thread is) runs one ``torch.isfinite(x).all()`` on a chunk-sized tensor, then
      waits. That gives the thread an OpenMP team of its own; with more OpenMP threads than
      cores, libgomp stops spinning at its barriers, and every parallel region of the
      update then pays for sleeping and waking its threads.
One warm-up update, then ``--repeats`` timed updates; a side's figure is their median.
The sides take turns over ``--rounds`` (ab, ba, ...); it prints each round, the medians
and the median and range of the per-round ratios.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))


def child(mode: str, t: int, n: int, repeats: int) -> dict:
    import torch
    from bench_learner import _make_batch

    from cts.algorithms.cts_ppo import CTSPPO
    from cts.config import RunConfig

    torch.manual_seed(0)
    cfg = RunConfig()
    algo = CTSPPO(cfg, "cpu")
    batch = _make_batch(algo, cfg, t, n, torch.Generator().manual_seed(0))
    if mode == "second_thread":
        ran = threading.Event()

        def handler() -> None:
            bool(torch.isfinite(batch.heightmap).all())
            ran.set()
            threading.Event().wait()  # stays alive, like a handler thread

        threading.Thread(target=handler, daemon=True).start()
        ran.wait()
    algo.update(batch)  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        algo.update(batch)
        times.append(time.perf_counter() - t0)
    return {"median": statistics.median(times), "threads": torch.get_num_threads()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", type=int, default=64, help="N, envs per batch")
    parser.add_argument("--steps", type=int, default=24, help="T, steps per env")
    parser.add_argument("--repeats", type=int, default=4, help="timed updates per side")
    parser.add_argument("--rounds", type=int, default=3, help="of both sides, in turn")
    parser.add_argument("--mode", choices=["main_only", "second_thread"], help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.mode:
        res = child(args.mode, args.steps, args.envs, args.repeats)
        print(json.dumps(res))
        os._exit(0)  # the parked handler thread must not hold the process

    def run(mode: str) -> dict:
        out = subprocess.run(
            [sys.executable, __file__, "--mode", mode, "--envs", str(args.envs),
             "--steps", str(args.steps), "--repeats", str(args.repeats)],
            capture_output=True, text=True, check=True,
        ).stdout  # fmt: skip
        return json.loads(out.strip().splitlines()[-1])

    res: dict[str, list[dict]] = {"main_only": [], "second_thread": []}
    for r in range(args.rounds):
        order = list(res) if r % 2 == 0 else list(reversed(res))
        for mode in order:
            res[mode].append(run(mode))
        a, b = res["main_only"][-1]["median"], res["second_thread"][-1]["median"]
        print(f"round {r + 1} ({', '.join(order)}): (a) {a:.2f}, (b) {b:.2f} s/update "
              f"({b / a:.2f})", flush=True)  # fmt: skip
    ratios = [b["median"] / a["median"]
              for a, b in zip(res["main_only"], res["second_thread"], strict=True)]  # fmt: skip
    a = statistics.median(x["median"] for x in res["main_only"])
    b = statistics.median(x["median"] for x in res["second_thread"])
    print(
        f"T x N = {args.steps} x {args.envs}, paper network sizes, {os.cpu_count()} cores, "
        f"{res['main_only'][0]['threads']} torch threads, {args.rounds} rounds"
    )
    print(f"{'run':<44}{'s/update':>9}")
    print(f"{'(a) torch on the main thread only':<44}{a:>9.2f}")
    print(f"{'(b) after one torch op on a second thread':<44}{b:>9.2f}")
    print(f"(b) / (a): {statistics.median(ratios):.2f} ({min(ratios):.2f}-{max(ratios):.2f})")


if __name__ == "__main__":
    main()
