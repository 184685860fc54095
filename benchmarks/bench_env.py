"""Env throughput against the physics-only bound, on one core, in one run.

    python benchmarks/bench_env.py [--envs 64] [--steps 300] [--chunk 25]

Two runs, each in its own process pinned to one core (peak RSS per process):
  (b) teacher: the full env, every env in the teacher group;
  (c) student: the full env with 15 % student envs (depth at the default update interval).
Each run interleaves, chunk by chunk (``--chunk`` policy steps), the env itself and its
bound (a): ``mj_step`` alone, replaying exactly the physics the env just ran. Every
``mj_step`` call the env made in the chunk is repeated on a second ``MjData`` from the
full integration state (positions, velocities, warm start, controls) the env gave it,
restored untimed before each call. The env's own ``mj_step`` calls are part of its time,
so (a) is faster than the env unless the timing itself is noisy; interleaving puts both
under the same machine conditions. Prints env-steps/s, env / bound, and what depth adds
to a student env's cost, timed around the env's depth update in run (c).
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

WARMUP_STEPS = 50


def _make_env(num_envs: int, student_fraction: float):
    from cts.config import RunConfig
    from sim.demo import spread_assignments
    from sim.env import Go1VecEnv

    cfg = RunConfig()
    env = Go1VecEnv(cfg.env, seed=0, num_envs=num_envs)
    rng = np.random.default_rng(0)
    env.assign(np.arange(num_envs), *spread_assignments(num_envs, student_fraction, rng))
    env.reset()
    return env


class _StateRecorder:
    """Stands in for the ``mujoco`` module inside the env: while ``recording``, keeps the
    full integration state right before every ``mj_step`` and the seconds spent doing so."""

    def __init__(self, mujoco_module) -> None:
        self._mujoco = mujoco_module
        self.spec = mujoco_module.mjtState.mjSTATE_INTEGRATION
        self.states: list[np.ndarray] = []
        self.recording = False
        self.seconds = 0.0

    def __getattr__(self, name: str):
        return getattr(self._mujoco, name)

    def mj_step(self, m, d) -> None:
        if self.recording:
            t0 = time.perf_counter()
            state = np.empty(self._mujoco.mj_stateSize(m, self.spec))
            self._mujoco.mj_getState(m, d, state, self.spec)
            self.states.append(state)
            self.seconds += time.perf_counter() - t0
        self._mujoco.mj_step(m, d)


def _replay(m, d, states: list[np.ndarray], spec, decimation: int) -> tuple[float, float]:
    """Seconds of ``mj_step`` over the recorded states on ``d``, and the largest |qpos|
    difference between a replayed step and the env's next recorded state (0 when the
    replay is exact; only pairs of states inside one policy step are compared, as the env
    resets robots between policy steps)."""
    import mujoco

    elapsed, mismatch = 0.0, 0.0
    nq = m.nq
    for k, state in enumerate(states):
        mujoco.mj_setState(m, d, state, spec)
        t0 = time.perf_counter()
        mujoco.mj_step(m, d)
        elapsed += time.perf_counter() - t0
        if k + 1 < len(states) and (k + 1) % decimation:
            nxt = states[k + 1][1 : 1 + nq]  # the state vector starts with time, then qpos
            mismatch = max(mismatch, float(np.abs(d.qpos - nxt).max()))
    return elapsed, mismatch


def run(num_envs: int, steps: int, chunk: int, student_fraction: float) -> dict:
    """The env and its replayed physics, interleaved chunk by chunk."""
    import mujoco

    from sim import env as env_module
    from sim.demo import trot_actions

    env = _make_env(num_envs, student_fraction)
    actions = [trot_actions(s, num_envs, env.policy_dt) for s in range(WARMUP_STEPS + steps)]
    update_depth, depth_s = env._update_depth, [0.0]

    def timed_update_depth(*args) -> None:
        t = time.perf_counter()
        update_depth(*args)
        depth_s[0] += time.perf_counter() - t

    env._update_depth = timed_update_depth
    recorder = _StateRecorder(mujoco)
    env_module.mujoco = recorder
    replay_data = mujoco.MjData(env.model)
    for s in range(WARMUP_STEPS):
        env.step(actions[s])
    depth_s[0] = 0.0
    env_s = bound_s = mismatch = 0.0
    for start in range(WARMUP_STEPS, WARMUP_STEPS + steps, chunk):
        recorder.states, recorder.seconds, recorder.recording = [], 0.0, True
        t0 = time.perf_counter()
        for s in range(start, min(start + chunk, WARMUP_STEPS + steps)):
            env.step(actions[s])
        env_s += time.perf_counter() - t0 - recorder.seconds
        recorder.recording = False
        seconds, worst = _replay(
            env.model, replay_data, recorder.states, recorder.spec, env.cfg.sim.decimation
        )
        bound_s += seconds
        mismatch = max(mismatch, worst)
    env_module.mujoco = mujoco
    samples = num_envs * steps
    return {"rate": samples / env_s, "bound": samples / bound_s, "depth_s": depth_s[0],
            "env_s": env_s, "mismatch": mismatch}  # fmt: skip


def child(mode: str, num_envs: int, steps: int, chunk: int) -> None:
    os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    res = run(num_envs, steps, chunk, 0.15 if mode == "student" else 0.0)
    res["mode"] = mode
    res["peak_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps(res))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", type=int, default=64)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--chunk", type=int, default=25, help="policy steps per interleave")
    parser.add_argument("--mode", choices=["teacher", "student"], help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.mode:
        child(args.mode, args.envs, args.steps, args.chunk)
        return
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    load = os.getloadavg()[0]
    res = {}
    for mode in ("teacher", "student"):
        out = subprocess.run(
            [sys.executable, __file__, "--mode", mode, "--envs", str(args.envs),
             "--steps", str(args.steps), "--chunk", str(args.chunk)],
            env=env, check=True, capture_output=True, text=True,
        ).stdout  # fmt: skip
        res[mode] = json.loads(out.strip().splitlines()[-1])
    n, n_student = args.envs, round(0.15 * args.envs)
    print(f"{n} envs, {args.steps} policy steps in chunks of {args.chunk}, one core; "
          f"load average before: {load:.2f}")  # fmt: skip
    print(f"{'run':<32}{'env-steps/s':>12}{'(a) bound':>11}{'env/bound':>11}{'peak RSS MB':>13}")
    rows = (("(b) env, teacher envs only", "teacher"),
            (f"(c) env, {n_student} student envs (15 %)", "student"))  # fmt: skip
    for label, key in rows:
        r = res[key]
        print(f"{label:<32}{r['rate']:>12,.0f}{r['bound']:>11,.0f}{r['rate'] / r['bound']:>11.2f}"
              f"{r['peak_mb']:>13.0f}")  # fmt: skip
    worst = max(r["mismatch"] for r in res.values())
    print(f"replay against the env's own next state: max |qpos difference| {worst:.1e}")
    c = res["student"]
    depth = c["depth_s"] / (args.steps * n_student)  # s per student env-step
    rest = (c["env_s"] - c["depth_s"]) / (args.steps * n)  # s per env-step without depth
    print(f"depth adds {depth / rest:.0%} to a student env's cost, timed in run (c): "
          f"{depth * 1e6:.0f} us per student env-step on top of {rest * 1e6:.0f} us, an "
          f"env-step's cost without depth in the same run")  # fmt: skip


if __name__ == "__main__":
    main()
