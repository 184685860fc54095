"""Step response of one leg joint under the paper's PD law, for each set of passive joint terms.

    python benchmarks/bench_actuator.py [--step 0.25] [--seconds 0.4] [--rounds 4]

One Go1, its trunk held still in the air (its free joint is put back every physics step),
every joint under the env's PD law (K_p 28, K_d 0.65, the torque limits, dt 0.005 s) with
its target at the default pose; at t = 0 the target of one joint jumps by ``--step`` rad
(one action unit is 0.25 rad). Per set of passive terms (MJCF joint damping, friction loss
and armature) and per joint (thigh, calf) it prints the time to 63 % and to 90 % of the
step, the overshoot and the error left at the end, and the 90 % times as ratios to the
first set's.

The sets: MuJoCo Menagerie's (damping 1/2/2, friction loss 0.2, armature 0.01, written for
its own stiff position servos), the terms of an IsaacLab/legged_gym implicit PD joint
(none), and armature alone; the config's default (``env.robot.joint_*``) is marked.

Then the cost of each set in the env: ``Go1VecEnv`` steps (40 envs on every training
terrain, the same random actions) under each set in turn, ``--rounds`` rounds of 100 policy
steps each, taking turns; it prints the median env-steps/s per set and its ratio to the
first (friction loss adds a constraint row per joint to MuJoCo's solver).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import mujoco
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from common.tasks import TRAIN_TASKS  # noqa: E402
from cts.config import make_config  # noqa: E402
from sim import go1  # noqa: E402
from sim.config import RobotConfig, SimConfig  # noqa: E402
from sim.env import Go1VecEnv  # noqa: E402

# (damping per joint kind (abduction, hip, knee) N*m*s/rad, friction loss N*m, armature kg*m^2)
SETS: dict[str, tuple[tuple[float, float, float], float, float]] = {
    "Menagerie": ((1.0, 2.0, 2.0), 0.2, 0.01),
    "none (implicit PD)": ((0.0, 0.0, 0.0), 0.0, 0.0),
    "armature 0.01 only": ((0.0, 0.0, 0.0), 0.0, 0.01),
}  # fmt: skip
JOINTS = {"thigh": 1, "calf": 2}  # FR leg, SDK order


def step_response(passive, joint: int, step: float, seconds: float) -> np.ndarray:
    """Joint angle minus its start [T] (rad) after the target of ``joint`` jumps by ``step``."""
    plane = '<geom type="plane" size="5 5 0.1" pos="0 0 -5"/>'
    damping, friction, armature = passive
    rob = RobotConfig(joint_damping=damping, joint_friction=friction, joint_armature=armature)
    m = mujoco.MjModel.from_xml_string(go1.scene_xml(plane, 1, robot=rob))
    d = mujoco.MjData(m)
    pose = np.array(rob.default_pose)
    hold = np.array([0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0])
    d.qpos[:7], d.qpos[7:] = hold, pose
    target = pose.copy()

    def run(steps: int) -> np.ndarray:
        out = np.zeros(steps)
        for k in range(steps):
            q, qd = d.qpos[7:], d.qvel[6:]
            d.ctrl[:] = np.clip(rob.kp * (target - q) - rob.kd * qd, -go1.TORQUE_LIMIT,
                                go1.TORQUE_LIMIT)  # fmt: skip
            mujoco.mj_step(m, d)
            d.qpos[:7], d.qvel[:6] = hold, 0.0
            out[k] = d.qpos[7 + joint]
        return out

    settle = run(round(1.0 / m.opt.timestep))  # 1 s at the default pose: the leg settles
    start = settle[-1]
    target[joint] += step
    return run(round(seconds / m.opt.timestep)) - start


def summary(x: np.ndarray, step: float, dt: float) -> dict[str, float]:
    """Times (ms) to 63 % and 90 % of the step, overshoot and the share reached at the end."""

    def first(frac: float) -> float:
        hit = np.flatnonzero(x >= frac * step)
        return float((hit[0] + 1) * dt) if hit.size else float("nan")

    return {"t63_ms": 1e3 * first(0.63), "t90_ms": 1e3 * first(0.90),
            "overshoot_pct": 100 * max(x.max() / step - 1, 0.0),
            "final_pct": 100 * x[-1] / step}  # fmt: skip


def throughput(rounds: int, envs: int = 40, steps: int = 100) -> dict[str, list[float]]:
    """Env-steps/s of each set, ``rounds`` rounds taking turns."""
    made = {}
    for name, (damping, friction, armature) in SETS.items():
        robot = {"joint_damping": list(damping), "joint_friction": friction,
                 "joint_armature": armature}  # fmt: skip
        env = Go1VecEnv(make_config({"env": {"robot": robot}}).env, seed=0, num_envs=envs)
        env.assign(np.arange(envs), np.arange(envs) % len(TRAIN_TASKS), 0, 0)
        env.reset()
        made[name] = env
    actions = np.random.default_rng(0).normal(0, 0.5, (steps, envs, 12)).astype(np.float32)
    rates: dict[str, list[float]] = {name: [] for name in made}
    for _ in range(rounds):
        for name, env in made.items():
            t0 = time.perf_counter()
            for a in actions:
                env.step(a)
            rates[name].append(steps * envs / (time.perf_counter() - t0))
    return rates


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--step", type=float, default=0.25, help="target jump, rad")
    parser.add_argument("--seconds", type=float, default=0.4)
    parser.add_argument("--rounds", type=int, default=4, help="throughput rounds (0: none)")
    args = parser.parse_args()
    rob, dt = RobotConfig(), SimConfig().dt
    default = (rob.joint_damping, rob.joint_friction, rob.joint_armature)
    print(f"target step {args.step} rad, K_p {rob.kp}, K_d {rob.kd}, trunk held in the air; "
          f"* the config's default")  # fmt: skip
    print(f"{'passive terms':<28}{'joint':<7}{'t63 ms':>8}{'t90 ms':>8}{'overshoot %':>13}"
          f"{'reached %':>11}{'t90 / first':>13}")  # fmt: skip
    base: dict[str, float] = {}
    for name, passive in SETS.items():
        mark = "*" if passive == default else " "
        for joint, j in JOINTS.items():
            s = summary(step_response(passive, j, args.step, args.seconds), args.step, dt)
            base.setdefault(joint, s["t90_ms"])
            print(f"{mark}{name:<27}{joint:<7}{s['t63_ms']:8.0f}{s['t90_ms']:8.0f}"
                  f"{s['overshoot_pct']:13.1f}{s['final_pct']:11.1f}"
                  f"{s['t90_ms'] / base[joint]:13.2f}")  # fmt: skip
    if args.rounds:
        rates = throughput(args.rounds)
        first = float(np.median(next(iter(rates.values()))))
        print(f"env throughput, 40 envs on the training terrains, {args.rounds} rounds of 100 "
              "steps taking turns (median, min-max):")  # fmt: skip
        for name, r in rates.items():
            med = float(np.median(r))
            print(f"  {name:<26}{med:8.0f} env-steps/s ({min(r):.0f}-{max(r):.0f})  "
                  f"x{med / first:.2f}")  # fmt: skip


if __name__ == "__main__":
    main()
