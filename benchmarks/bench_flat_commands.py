"""A velocity task's tile under the training's own sampled commands: what a checkpoint
fails, and the success share a perfect command follower would reach (the bound).

    python benchmarks/bench_flat_commands.py --checkpoint runs/x/checkpoints/model_004000.pt
        [--config configs/compact_cpu.yaml] [--envs 64] [--student]
        [--terrain flat|ascend|descend] [--level 0]

The training's curriculum rule on the velocity tasks: a success needs more than half the
tile (4 m) from the spawn point at the end of the episode, a failure less than half the
commanded distance. Commands (v_x, v_y and a world heading that w_z follows) are drawn
uniformly from the config's ranges at reset and again every ``resample_interval_s``, with a
random spawn heading.

- The bound: a perfect follower integrates the same kind of commands exactly (Monte
  Carlo, 50,000 episodes); its distance is its commanded distance, so it never fails, and
  it succeeds when the commands carry it more than 4 m from its spawn. It is printed for
  both command schemes: the env's heading commands (w_z from the heading error) and the
  uniform w_z the env drew before them, so that the two caps stand side by side.
- The policy: ``--envs`` episodes of the whole episode length on the terrain's tile at the
  level (flat level 0 by default), as training runs them (sampled actions, the teacher
  path unless ``--student``). Per episode it records the outcome, what ended it, the
  commands and the mean velocity error per command component, and prints the outcome
  shares by kind of command (mostly forward, backward, sideways, turning), so that a
  failure can be told apart: a robot that follows its commands and still counts as failed
  would mean the rule misjudges it.
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from common.tasks import NUM_LEVELS, STUDENT, TEACHER, TRAIN_TASKS  # noqa: E402
from cts.config import load_config  # noqa: E402
from evaluation.episodes import load_policy  # noqa: E402
from sim.commands import heading_yaw_rate  # noqa: E402
from sim.env import Go1VecEnv  # noqa: E402
from sim.terrains import TERRAIN_SPECS  # noqa: E402

SCHEMES = ("heading", "uniform w_z")
VELOCITY_TASKS = tuple(s.name for s in TERRAIN_SPECS if s.train and not s.point_tracking)


def perfect_follower(cfg, episodes: int, rng: np.random.Generator, scheme: str) -> np.ndarray:
    """Distance from the spawn (m) at the end of ``episodes`` episodes of exact command
    following, commands resampled as the env does; ``scheme``: w_z from a drawn heading
    (``sim.commands.heading_yaw_rate``) or drawn uniformly from its range."""
    c, dt = cfg.env.commands, cfg.env.sim.policy_dt
    steps = round(cfg.env.sim.episode_length_s / dt)
    every = round(c.resample_interval_s / dt)
    pos, yaw = np.zeros((episodes, 2)), rng.uniform(-np.pi, np.pi, episodes)
    for k in range(steps):
        if k % every == 0:
            vx = rng.uniform(*c.velocity_vx, episodes)
            vy = rng.uniform(*c.velocity_vy, episodes)
            wz = rng.uniform(*c.velocity_wz, episodes)
            heading = rng.uniform(-np.pi, np.pi, episodes)
        if scheme == "heading":
            wz = heading_yaw_rate(heading, yaw, c)
        co, si = np.cos(yaw), np.sin(yaw)
        pos[:, 0] += (co * vx - si * vy) * dt
        pos[:, 1] += (si * vx + co * vy) * dt
        yaw += wz * dt
    return np.linalg.norm(pos, axis=1)


def kind_of(cmd: np.ndarray) -> str:
    """The dominant part of a command (v_x, v_y, w_z), speeds in m/s, w_z as 0.3 m * w_z."""
    vx, vy, wz = cmd
    parts = {"forward": max(vx, 0), "backward": max(-vx, 0), "sideways": abs(vy),
             "turning": 0.3 * abs(wz)}  # fmt: skip
    return max(parts, key=parts.get)


@torch.no_grad()
def run_policy(
    cfg, checkpoint: Path, envs: int, student: bool, seed: int, terrain: str, level: int
) -> list[dict]:
    """The first episode of each of ``envs`` envs on ``terrain``'s tile at ``level``, one
    row each, with actions sampled around the policy's mean as training samples them."""
    policy, _ = load_policy(checkpoint, cfg)
    env = Go1VecEnv(cfg.env, seed=seed, num_envs=envs)
    group = STUDENT if student else TEACHER
    env.assign(np.arange(envs), TRAIN_TASKS.index(terrain), level, group)
    steps = env.max_episode_steps
    cmds = np.zeros((steps, envs, 3), np.float32)  # the command in force at each step
    err = np.zeros((steps, envs, 3), np.float32)  # the base velocity's error against it
    students = np.arange(envs) if student else np.arange(0)
    hidden = policy.initial_hidden(students.size)
    first: dict[int, object] = {}
    obs = env.reset()
    for t in range(steps):
        cmds[t] = env.commands
        a = policy.act(obs, students, hidden)
        policy.distribution.update(a.mean)
        res = env.step(policy.distribution.sample().numpy())
        err[t, :, :2] = res.base_lin_vel[:, :2] - cmds[t, :, :2]
        err[t, :, 2] = res.base_ang_vel[:, 2] - cmds[t, :, 2]
        for o in res.outcomes:
            first.setdefault(o.slot, o)
        hidden = a.hidden
        hidden[torch.as_tensor((res.terminated | res.timed_out)[students])] = 0.0
        obs = res.obs
    rows = []
    for i, o in sorted(first.items()):
        n = o.length
        rows.append({
            "kind": kind_of(cmds[0, i]), "success": o.success, "failure": o.failure,
            "terminated": o.terminated, "ended_by": o.ended_by, "distance": o.distance,
            "commanded": o.commanded_distance, "err": np.abs(err[:n, i]).mean(0),
        })  # fmt: skip
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, help="without one: the bounds only")
    parser.add_argument("--config", type=Path, default=ROOT / "configs" / "compact_cpu.yaml")
    parser.add_argument("--envs", type=int, default=64)
    parser.add_argument("--student", action="store_true")
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--terrain", choices=VELOCITY_TASKS, default="flat")
    parser.add_argument("--level", type=int, choices=range(NUM_LEVELS), default=0)
    args = parser.parse_args()
    cfg = load_config(args.config)
    shares = {}
    for scheme in SCHEMES:
        d = perfect_follower(cfg, 50_000, np.random.default_rng(args.seed), scheme)
        shares[scheme] = float((d > cfg.env.terrain.tile_size / 2).mean())
        print(f"perfect follower, {scheme} commands: success {100 * shares[scheme]:.1f} %, "
              f"failure 0 % (median distance {np.median(d):.2f} m)")  # fmt: skip
    bound = shares["heading"]  # the env's scheme
    if args.checkpoint is None:
        return
    rows = run_policy(
        cfg, args.checkpoint, args.envs, args.student, args.seed, args.terrain, args.level
    )
    succ = np.mean([r["success"] for r in rows])
    fail = np.mean([r["failure"] for r in rows])
    fell = np.mean([r["terminated"] for r in rows])
    print(f"policy ({'student' if args.student else 'teacher'} path, {args.terrain} level "
          f"{args.level}, {len(rows)} episodes): success {100 * succ:.1f} % "
          f"({succ / bound:.2f} of the bound), failure {100 * fail:.1f} %, fell "
          f"{100 * fell:.1f} %")  # fmt: skip
    ends = Counter(r["ended_by"] for r in rows)
    print("ended by: " + ", ".join(f"{cause} {n}" for cause, n in ends.most_common()))
    print(
        "| first command | episodes | success | failure | fell | mean abs error v_x / v_y "
        "/ w_z | distance / commanded |"
    )
    print("|---|---|---|---|---|---|---|")
    for kind in ("forward", "backward", "sideways", "turning"):
        sel = [r for r in rows if r["kind"] == kind]
        if not sel:
            continue
        e = np.mean([r["err"] for r in sel], axis=0)
        ratio = np.median([r["distance"] / max(r["commanded"], 1e-6) for r in sel])
        print(f"| {kind} | {len(sel)} | {100 * np.mean([r['success'] for r in sel]):.0f} % | "
              f"{100 * np.mean([r['failure'] for r in sel]):.0f} % | "
              f"{100 * np.mean([r['terminated'] for r in sel]):.0f} % | "
              f"{e[0]:.2f} / {e[1]:.2f} / {e[2]:.2f} | {ratio:.2f} |")  # fmt: skip


if __name__ == "__main__":
    main()
