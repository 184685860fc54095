"""Env throughput against the physics-only bound, on one core, in one run.

    python benchmarks/bench_env.py [--envs 64] [--steps 300]

Three measurements, each in its own process pinned to one core (peak RSS per process):
  (a) bound:   mj_step alone, replaying the env's own physics: each of the ``decimation``
               mj_step calls of every policy step of run (b) from the exact state and
               controls the env gave it (restored untimed before each call);
  (b) teacher: the full env, every env in the teacher group;
  (c) student: the full env with 15 % student envs (depth at the default update interval).
Prints env-steps/s, (b)/(a), and what depth adds to a student env's cost: timed directly
around the env's depth update in (c), and as the difference of (c) and (b).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _make_env(num_envs: int, student_fraction: float):
    from common.config import RunConfig
    from services.actor.sim.demo import spread_assignments
    from services.actor.sim.env import Go1VecEnv

    cfg = RunConfig()
    env = Go1VecEnv(cfg.env, seed=0, num_envs=num_envs)
    rng = np.random.default_rng(0)
    env.assign(np.arange(num_envs), *spread_assignments(num_envs, student_fraction, rng))
    env.reset()
    return env


def run_env(num_envs: int, steps: int, student_fraction: float) -> tuple[float, float]:
    """Full env steps/s (env-steps = policy steps x envs), and the seconds of it spent
    updating depth images."""
    from services.actor.sim.demo import trot_actions

    env = _make_env(num_envs, student_fraction)
    actions = [trot_actions(s, num_envs, env.policy_dt) for s in range(steps + 50)]
    update_depth, depth_time = env._update_depth, [0.0]

    def timed_update_depth(*args) -> None:
        t = time.perf_counter()
        update_depth(*args)
        depth_time[0] += time.perf_counter() - t

    env._update_depth = timed_update_depth
    for s in range(50):
        env.step(actions[s])
    depth_time[0] = 0.0
    t0 = time.perf_counter()
    for s in range(50, 50 + steps):
        env.step(actions[s])
    return num_envs * steps / (time.perf_counter() - t0), depth_time[0]


class _StateRecorder:
    """Stands in for the ``mujoco`` module inside the env: records the full integration
    state (qpos, qvel, warm start, ctrl, ...) right before every ``mj_step``, so that the
    bound can replay exactly the states and controls the env produced."""

    def __init__(self, mujoco_module) -> None:
        self._mujoco = mujoco_module
        self.spec = mujoco_module.mjtState.mjSTATE_INTEGRATION
        self.states: list[np.ndarray] = []
        self.recording = False

    def __getattr__(self, name: str):
        return getattr(self._mujoco, name)

    def mj_step(self, m, d) -> None:
        if self.recording:
            state = np.empty(self._mujoco.mj_stateSize(m, self.spec))
            self._mujoco.mj_getState(m, d, state, self.spec)
            self.states.append(state)
        self._mujoco.mj_step(m, d)


def run_bound(num_envs: int, steps: int) -> float:
    """mj_step alone, replaying the env's own physics: every ``mj_step`` of ``steps`` policy
    steps (``decimation`` each) from the exact state and controls the env gave it."""
    import mujoco

    from services.actor.sim import env as env_module
    from services.actor.sim.demo import trot_actions

    env = _make_env(num_envs, 0.0)
    recorder = _StateRecorder(mujoco)
    env_module.mujoco = recorder
    try:
        for s in range(50 + steps):  # the same trajectory as run_env's (b), recorded after 50
            recorder.recording = s >= 50
            env.step(trot_actions(s, num_envs, env.policy_dt))
    finally:
        env_module.mujoco = mujoco
    m, d = env.model, env.data
    elapsed = 0.0
    for state in recorder.states:
        mujoco.mj_setState(m, d, state, recorder.spec)
        t0 = time.perf_counter()
        mujoco.mj_step(m, d)
        elapsed += time.perf_counter() - t0
    return num_envs * len(recorder.states) / env.cfg.sim.decimation / elapsed


def child(mode: str, num_envs: int, steps: int) -> None:
    os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    depth_s = 0.0
    if mode == "bound":
        rate = run_bound(num_envs, steps)
    else:
        rate, depth_s = run_env(num_envs, steps, 0.15 if mode == "student" else 0.0)
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps({"mode": mode, "rate": rate, "depth_s": depth_s, "peak_mb": peak_mb}))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", type=int, default=64)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--mode", choices=["bound", "teacher", "student"], help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.mode:
        child(args.mode, args.envs, args.steps)
        return
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    res = {}
    for mode in ("bound", "teacher", "student"):
        out = subprocess.run(
            [sys.executable, __file__, "--mode", mode, "--envs", str(args.envs),
             "--steps", str(args.steps)],
            env=env, check=True, capture_output=True, text=True,
        ).stdout  # fmt: skip
        res[mode] = json.loads(out.strip().splitlines()[-1])
    n, n_student = args.envs, round(0.15 * args.envs)
    a, b, c = (res[k]["rate"] for k in ("bound", "teacher", "student"))
    per_env_b = 1.0 / b  # s per env-step, teacher env
    depth_add = (1.0 / c - 1.0 / b) * n / n_student  # extra s per student env-step
    depth_timed = res["student"]["depth_s"] / (args.steps * n_student)  # timed directly
    print(f"{n} envs, {args.steps} policy steps, one core")
    print(f"{'run':<34}{'env-steps/s':>12}{'vs bound':>10}{'peak RSS MB':>13}")
    rows = [("(a) bound: mj_step alone", a), ("(b) env, teacher envs only", b),
            (f"(c) env, {n_student} student envs (15 %)", c)]  # fmt: skip
    for (label, rate), key in zip(rows, ("bound", "teacher", "student"), strict=True):
        print(f"{label:<34}{rate:>12,.0f}{rate / a:>10.2f}{res[key]['peak_mb']:>13.0f}")
    print(
        f"depth adds {depth_timed / per_env_b:.0%} to a student env's cost, timed in the "
        f"env ({depth_timed * 1e6:.0f} us per student env-step; a teacher env-step takes "
        f"{per_env_b * 1e6:.0f} us)"
    )
    print(f"  from the difference of (c) and (b): {depth_add / per_env_b:.0%} "
          f"({depth_add * 1e6:.0f} us), which includes run-to-run physics noise")  # fmt: skip


if __name__ == "__main__":
    main()
