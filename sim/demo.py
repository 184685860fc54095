"""Simulation demo: steps a batch of Go1 envs across all training terrains.

``python -m sim.demo [--config run.yaml] [--envs N] [--steps 1100] [--out out]``
prints
env-steps/s, episode outcomes per terrain, and writes the terrain map and a depth image
(see ``pictures``). Actions are a small open-loop trot around the default pose, so the
robots move without a trained policy.
"""

from __future__ import annotations

import argparse
import time
from collections import Counter
from pathlib import Path

import numpy as np

from common.tasks import NUM_LEVELS, STUDENT, TEACHER, TRAIN_TASKS
from cts.config import RunConfig, load_config
from sim.env import Go1VecEnv
from sim.pictures import write_pictures


def spread_assignments(
    num_envs: int, student_fraction: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Tasks cycling over the training tasks, random levels, the first share as students."""
    task = np.arange(num_envs) % len(TRAIN_TASKS)
    level = rng.integers(0, NUM_LEVELS, num_envs)
    group = np.full(num_envs, TEACHER, np.int8)
    group[: round(student_fraction * num_envs)] = STUDENT
    return task, level, group


def trot_actions(step: int, num_envs: int, policy_dt: float) -> np.ndarray:
    """Open-loop diagonal-pair trot [N, 12] (action units), 2 Hz."""
    phase = 2 * np.pi * 2.0 * step * policy_dt
    swing = np.array([np.sin(phase), np.sin(phase + np.pi)] * 2)[[0, 1, 1, 0]]  # FR FL RR RL
    a = np.zeros((num_envs, 12), np.float32)
    a[:, 1::3] = 0.6 * swing  # thigh
    a[:, 2::3] = -0.6 * np.maximum(swing, 0)  # calf lifts the swing leg
    return a


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, help="YAML run config (overrides the defaults)")
    parser.add_argument("--envs", type=int, help="number of envs (default: env.num_envs, 64)")
    parser.add_argument("--steps", type=int, default=1100, help="policy steps (50 Hz)")
    parser.add_argument("--out", type=Path, default=Path("out"))
    args = parser.parse_args()
    cfg = load_config(args.config) if args.config else RunConfig()
    rng = np.random.default_rng(cfg.seed)
    n = args.envs or cfg.env.num_envs
    env = Go1VecEnv(cfg.env, seed=cfg.seed, num_envs=n)
    env.assign(np.arange(n), *spread_assignments(n, cfg.student_fraction, rng))
    env.reset()
    ends: Counter[tuple[str, str]] = Counter()
    t0 = time.perf_counter()
    for step in range(args.steps):
        res = env.step(trot_actions(step, n, env.policy_dt))
        for o in res.outcomes:
            kind = "success" if o.success else "failure" if o.failure else "neither"
            ends[(TRAIN_TASKS[o.task], kind)] += 1
    elapsed = time.perf_counter() - t0
    print(f"{n} envs x {args.steps} steps in {elapsed:.2f} s: "
          f"{n * args.steps / elapsed:,.0f} env-steps/s "
          f"({n * args.steps * env.policy_dt / elapsed:,.1f}x real time)")  # fmt: skip
    for (task, kind), count in sorted(ends.items()):
        print(f"  episodes ended on {task:<11} {kind:<8} {count}")
    print(f"  physics blow-ups: {env.physics_blowups}")
    for path in write_pictures(args.out, cfg.env, cfg.seed):
        print(f"wrote {path}")


if __name__ == "__main__":
    main()
