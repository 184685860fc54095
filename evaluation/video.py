"""A checkpoint's policy walking one tile, as a GIF: ``python -m evaluation.video``.

    python -m evaluation.video --checkpoint runs/cts-moe-compact/checkpoints/model_001500.pt \\
        --config configs/compact_cpu.yaml --terrain ascend --level 1 --vx 0.75 --out walk.gif

One robot on the training map's tile (``--terrain``, ``--level``) under a held forward
command, acting through the deployable student path (``--teacher``: the teacher path),
until it falls, crosses the tile's goal line or ``--seconds`` pass. Frames come from
MuJoCo's offscreen renderer (``MUJOCO_GL``, default ``egl``; ``osmesa`` also works where
its library is installed) with a camera following the robot. Where offscreen rendering is
not possible, or with ``--plot``, it writes a top-down plot of the base's path over the
tile's height image instead (a PNG beside ``--out``) and says so.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is imported

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

from common.tasks import STUDENT, TEACHER, TERRAINS
from cts.config import load_config, make_config
from cts.modules.cts_policy import CTSPolicy
from cts.storage.checkpoint import CheckpointError
from evaluation.episodes import load_policy
from sim.env import Go1VecEnv

POLICY_STEPS_PER_FRAME = 2  # 50 Hz policy -> 25 frames/s


@torch.no_grad()
def walk(
    env: Go1VecEnv, policy: CTSPolicy, student: bool, seconds: float, on_step=None
) -> tuple[np.ndarray, str]:
    """Steps env slot 0 with the policy's action mean; ``on_step(k)`` after each step.
    Returns the base's world xy path [K, 2] and how the walk ended."""
    obs = env.reset()
    finish = env.terrain.waypoints(int(env.task[0]), int(env.level[0]))[-1, 0]
    students = np.arange(1) if student else np.arange(0)
    hidden = policy.initial_hidden(students.size)
    path = [env.qpos[0, 0:2].copy()]
    for k in range(round(seconds / env.policy_dt)):
        a = policy.act(obs, students, hidden)
        hidden, mean = a.hidden, a.mean
        res = env.step(mean.numpy())
        if res.terminated[0]:
            return np.array(path), "fell"
        path.append(env.qpos[0, 0:2].copy())
        if on_step is not None:
            on_step(k)
        if env.qpos[0, 0] >= finish:
            return np.array(path), "crossed the goal line"
        obs = res.obs
    return np.array(path), f"walked {seconds:g} s"


def render_gif(env: Go1VecEnv, policy: CTSPolicy, student: bool, seconds: float, out: Path,
               size: tuple[int, int]) -> str:  # fmt: skip
    """Walks and writes the GIF; raises whatever the offscreen renderer raises."""
    import mujoco
    from PIL import Image

    renderer = mujoco.Renderer(env.model, size[1], size[0])
    camera = mujoco.MjvCamera()
    camera.distance, camera.azimuth, camera.elevation = 2.2, 135.0, -20.0
    frames = []

    def frame(k: int) -> None:
        if k % POLICY_STEPS_PER_FRAME:
            return
        camera.lookat[:] = env.qpos[0, 0:3]
        renderer.update_scene(env.data, camera)
        frames.append(Image.fromarray(renderer.render()))

    _, ending = walk(env, policy, student, seconds, frame)
    renderer.close()
    if not frames:
        raise RuntimeError("the walk ended before the first frame")
    ms = round(1000 * POLICY_STEPS_PER_FRAME * env.policy_dt)
    frames[0].save(out, save_all=True, append_images=frames[1:], duration=ms, loop=0)
    return f"{ending}; {len(frames)} frames"


def plot_path(env: Go1VecEnv, policy: CTSPolicy, student: bool, seconds: float,
              out: Path) -> str:  # fmt: skip
    """Walks and writes a top-down plot of the base's path over the tile's heights."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path, ending = walk(env, policy, student, seconds)
    task, level = int(env.task[0]), int(env.level[0])
    ox, oy = env.terrain.tile_origin(task, level)
    ts, grid = env.terrain.tile_size, env.terrain.grid
    xs, ys = np.meshgrid(ox + np.linspace(0, ts, 400), oy + np.linspace(0, ts, 400), indexing="ij")
    heights = grid.sample(xs, ys)
    fig, ax = plt.subplots(figsize=(6, 6))
    im = ax.imshow(heights.T, origin="lower", extent=(ox, ox + ts, oy, oy + ts), cmap="terrain")
    fig.colorbar(im, ax=ax, label="terrain height (m)")
    ax.plot(path[:, 0], path[:, 1], "r-", lw=2, label="base path")
    ax.plot(path[0, 0], path[0, 1], "wo", label="start")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(loc="upper left")
    ax.set_title(f"{TERRAINS[task]} level {level}: {ending}")
    fig.tight_layout()
    fig.savefig(out, dpi=80)
    plt.close(fig)
    return ending


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, required=True)
    parser.add_argument("--config", type=Path, help="its networks (default: the paper's)")
    parser.add_argument("--terrain", choices=TERRAINS, default="flat")
    parser.add_argument("--level", type=int, default=0)
    parser.add_argument("--vx", type=float, default=0.75, help="forward command, m/s")
    parser.add_argument("--seconds", type=float, default=8.0, help="at most, simulated")
    parser.add_argument("--out", type=Path, default=Path("walk.gif"))
    parser.add_argument("--size", type=int, nargs=2, default=(320, 240), metavar=("W", "H"))
    parser.add_argument("--teacher", action="store_true", help="the teacher path")
    parser.add_argument("--plot", action="store_true", help="the top-down path plot only")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    cfg = load_config(args.config) if args.config else make_config()
    try:
        policy, iteration = load_policy(args.checkpoint, cfg)
    except (CheckpointError, OSError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    sim = cfg.env.sim.model_copy(update={"episode_length_s": args.seconds + 1.0})
    env = Go1VecEnv(cfg.env.model_copy(update={"sim": sim}), seed=args.seed, num_envs=1)
    env.assign(np.array([0]), TERRAINS.index(args.terrain), args.level,
               TEACHER if args.teacher else STUDENT)  # fmt: skip
    env.fix_commands(np.array([[args.vx, 0.0, 0.0]], np.float32))
    student = not args.teacher
    label = f"{args.checkpoint.name} (iteration {iteration})"
    if not args.plot:
        try:
            args.out.parent.mkdir(parents=True, exist_ok=True)
            print(f"{args.out}: {label}, " + render_gif(env, policy, student, args.seconds,
                                                        args.out, tuple(args.size)))  # fmt: skip
            return 0
        except Exception as err:  # no GL context here, most often
            print(f"offscreen rendering is not available ({type(err).__name__}: {err}); "
                  "writing the top-down path plot instead", file=sys.stderr)  # fmt: skip
    png = args.out.with_suffix(".png")
    png.parent.mkdir(parents=True, exist_ok=True)
    print(f"{png}: {label}, " + plot_path(env, policy, student, args.seconds, png))
    return 0


if __name__ == "__main__":
    sys.exit(main())
