"""In-process trainer throughput against the env alone, on this CPU, in one run.

    python benchmarks/bench_trainer.py [--config configs/compact_cpu.yaml] [--iterations 4]
                                       [--threads 2] [--rounds 3]

Two measurements of the same config, each in its own process with ``--threads`` torch
threads on the first ``--threads`` cores, taking turns over ``--rounds`` (ab, ba, ab, ...)
so that the machine's drift does not enter the ratio:
  (a) env alone: ``Go1VecEnv.step`` with the trainer's assignments and random actions, the
      bound the trainer cannot beat;
  (b) trainer:   ``Trainer.train`` (rollout with policy inference, then the full update),
      after one warm-up iteration; env-steps/s over the timed iterations, and how its time
      splits between collecting and updating.
It prints each round, then the median of each side and the median and range of the
per-round ratios.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _pin(threads: int) -> None:
    import torch

    cores = sorted(os.sched_getaffinity(0))[:threads]
    os.sched_setaffinity(0, set(cores))
    torch.set_num_threads(threads)


def run_env(cfg, steps: int) -> dict:
    from services.actor.assignments import fixed_assignments
    from sim.env import Go1VecEnv

    env = Go1VecEnv(cfg.env, seed=cfg.seed)
    env.assign(np.arange(env.num_envs), *fixed_assignments(cfg, env.rng))
    env.reset()
    rng = np.random.default_rng(0)
    actions = rng.normal(0, 0.5, (steps + 10, env.num_envs, 12)).astype(np.float32)
    for a in actions[:10]:
        env.step(a)
    t0 = time.perf_counter()
    for a in actions[10:]:
        env.step(a)
    return {"rate": env.num_envs * steps / (time.perf_counter() - t0)}


def run_trainer(cfg, iterations: int) -> dict:
    from cts.runners.inprocess import Trainer

    with tempfile.TemporaryDirectory() as tmp, contextlib.redirect_stdout(io.StringIO()):
        tr = Trainer(cfg, Path(tmp), resume=False)
        tr.train(1)  # warm-up
        collect = update = 0.0
        collect_fn, update_fn = tr.collect, tr.alg.update

        def timed_collect():
            nonlocal collect
            t = time.perf_counter()
            out = collect_fn()
            collect += time.perf_counter() - t
            return out

        def timed_update(batch):
            nonlocal update
            t = time.perf_counter()
            out = update_fn(batch)
            update += time.perf_counter() - t
            return out

        tr.collect, tr.alg.update = timed_collect, timed_update
        t0 = time.perf_counter()
        tr.train(iterations)
        wall = time.perf_counter() - t0
    samples = iterations * cfg.env.num_envs * cfg.trainer.steps_per_env
    return {"rate": samples / wall, "collect": collect, "update": update, "wall": wall}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, default=Path("configs/compact_cpu.yaml"))
    parser.add_argument("--iterations", type=int, default=4)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=3, help="of both sides, in turn")
    parser.add_argument("--mode", choices=["env", "trainer"], help=argparse.SUPPRESS)
    args = parser.parse_args()
    from cts.config import load_config

    cfg = load_config(args.config)
    if args.mode:
        _pin(args.threads)
        steps = args.iterations * cfg.trainer.steps_per_env
        out = run_env(cfg, steps) if args.mode == "env" else run_trainer(cfg, args.iterations)
        print(json.dumps(out))
        return
    env = dict(os.environ, OMP_NUM_THREADS=str(args.threads), MKL_NUM_THREADS=str(args.threads))

    def run(mode: str) -> dict:
        cmd = [sys.executable, __file__, "--mode", mode, "--config", str(args.config),
               "--iterations", str(args.iterations), "--threads", str(args.threads)]  # fmt: skip
        out = subprocess.run(cmd, env=env, check=True, capture_output=True, text=True).stdout
        return json.loads(out.strip().splitlines()[-1])

    n, steps = cfg.env.num_envs, cfg.trainer.steps_per_env
    print(f"{args.config}: {n} envs x {steps} steps per iteration, {args.iterations} timed "
          f"iterations, {args.threads} threads, {args.rounds} rounds, load average "
          f"{os.getloadavg()[0]:.2f}")  # fmt: skip
    res: dict[str, list[dict]] = {"env": [], "trainer": []}
    for r in range(args.rounds):
        order = ("env", "trainer") if r % 2 == 0 else ("trainer", "env")
        for mode in order:
            res[mode].append(run(mode))
        e, t = res["env"][-1]["rate"], res["trainer"][-1]["rate"]
        print(f"round {r + 1} ({', '.join(order)}): env alone {e:,.0f}, trainer {t:,.0f} "
              f"env-steps/s ({t / e:.2f})", flush=True)  # fmt: skip
    ratios = [t["rate"] / e["rate"] for e, t in zip(res["env"], res["trainer"], strict=True)]
    e_med = statistics.median(x["rate"] for x in res["env"])
    t_med = statistics.median(x["rate"] for x in res["trainer"])
    print(f"{'run':<30}{'env-steps/s':>12}   vs env alone, median (min-max)")
    print(f"{'(a) env alone, random actions':<30}{e_med:>12,.0f}")
    print(f"{'(b) in-process trainer':<30}{t_med:>12,.0f}   {statistics.median(ratios):.2f} "
          f"({min(ratios):.2f}-{max(ratios):.2f})")  # fmt: skip
    collect = statistics.median(t["collect"] / t["wall"] for t in res["trainer"])
    update = statistics.median(t["update"] / t["wall"] for t in res["trainer"])
    per_it = statistics.median(t["wall"] for t in res["trainer"]) / args.iterations
    print(
        f"trainer time (medians): collect {collect:.0%} (env + policy inference), update "
        f"{update:.0%}, {per_it:.2f} s per iteration"
    )


if __name__ == "__main__":
    main()
