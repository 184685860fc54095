"""Evaluation throughput: the episode runner against the bare policy-and-env loop, in turns.

    python benchmarks/bench_evaluation.py [--config configs/default.yaml] [--envs 64]
        [--steps 200] [--rounds 3]

Both step ``--envs`` student-group envs on flat ground with a held forward command through
the deployable student path (depth, history, GRU) of an untrained policy at the config's
network sizes, ``--steps`` policy steps each:
  (a) bound: ``CTSPolicy.act`` + ``Go1VecEnv.step``, nothing recorded;
  (b) ours:  ``EpisodeRunner.run`` on ``--envs`` protocol episodes whose time limit is
      ``--steps`` policy steps (an untrained robot stands until then), recording tracking
      errors, router weights and expert similarity.
The two take turns in this process over ``--rounds`` (ab, ba, ab, ...), so that the
machine's drift does not enter the ratio. Prints each round, the medians, the median and
range of the per-round ratios, and what a full protocol run of one method (2,160 episodes
of at most 1,000 steps) takes at (b)'s median rate.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common.tasks import STUDENT, TERRAINS
from cts.config import load_config
from cts.modules.cts_policy import CTSPolicy
from evaluation.episodes import EpisodeRunner
from evaluation.protocol import protocol_grid
from sim.env import Go1VecEnv


@torch.no_grad()
def bound(cfg, policy: CTSPolicy, envs: int, steps: int) -> float:
    env = Go1VecEnv(cfg.env, seed=0, num_envs=envs)
    env.assign(np.arange(envs), TERRAINS.index("flat"), 0, STUDENT)
    env.fix_commands(np.tile(np.array([[0.75, 0.0, 0.0]], np.float32), (envs, 1)))
    obs = env.reset()
    students = np.arange(envs)
    hidden = policy.initial_hidden(envs)
    t0 = time.perf_counter()
    for _ in range(steps):
        a = policy.act(obs, students, hidden)
        hidden = a.hidden
        obs = env.step(a.mean.numpy()).obs
    return envs * steps / (time.perf_counter() - t0)


def ours(cfg, policy: CTSPolicy, envs: int, steps: int) -> tuple[float, int]:
    sim = cfg.env.sim.model_copy(update={"episode_length_s": steps * cfg.env.sim.policy_dt})
    cfg = cfg.model_copy(update={"env": cfg.env.model_copy(update={"sim": sim})})
    specs = protocol_grid(episodes=envs, terrains=("F",), levels=(0,), commands=(0.75,))
    runner = EpisodeRunner(cfg, policy, envs, seed=0)
    t0 = time.perf_counter()
    res = runner.run(specs)
    wall = time.perf_counter() - t0
    done = sum(r.length for r in res.records)
    return done / wall, done


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, default=Path("configs/default.yaml"))
    parser.add_argument("--envs", type=int, default=64)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--rounds", type=int, default=3, help="of both sides, in turn")
    args = parser.parse_args()
    cfg = load_config(args.config)
    torch.manual_seed(0)
    policy = CTSPolicy(cfg.policy, cfg.env).eval()
    print(
        f"{args.config}: {args.envs} student envs x {args.steps} steps, {os.cpu_count()} cores, "
        f"{torch.get_num_threads()} torch threads, {args.rounds} rounds, load average "
        f"{os.getloadavg()[0]:.2f}"
    )
    rates: dict[str, list[float]] = {"bound": [], "ours": []}
    for r in range(args.rounds):
        order = ("bound", "ours") if r % 2 == 0 else ("ours", "bound")
        for side in order:
            if side == "bound":
                rates["bound"].append(bound(cfg, policy, args.envs, args.steps))
            else:
                rates["ours"].append(ours(cfg, policy, args.envs, args.steps)[0])
        a, b = rates["bound"][-1], rates["ours"][-1]
        print(f"round {r + 1} ({', '.join(order)}): (a) {a:,.0f}, (b) {b:,.0f} env-steps/s "
              f"({b / a:.2f})", flush=True)  # fmt: skip
    ratios = [b / a for a, b in zip(rates["bound"], rates["ours"], strict=True)]
    a, b = statistics.median(rates["bound"]), statistics.median(rates["ours"])
    print(f"{'run':<40}{'env-steps/s':>12}   (median)")
    print(f"{'(a) bound: policy + env.step':<40}{a:>12,.0f}")
    print(f"{'(b) EpisodeRunner (recording)':<40}{b:>12,.0f}")
    print(f"(b) / (a): {statistics.median(ratios):.2f} ({min(ratios):.2f}-{max(ratios):.2f})")
    full = 2160 * 1000 / b
    print(f"a full protocol run of one method at (b)'s rate: at most {full / 60:.0f} min")


if __name__ == "__main__":
    main()
