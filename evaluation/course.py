"""The long course: seen and unseen terrains chained along +x, driven by pure pursuit.

One robot walks the course (``build_course_map``) at a fixed forward command while a
pure-pursuit controller turns it back onto the centreline: with the look-ahead point
P = (x + L, y_c) on the centreline, l its distance and alpha the angle from the robot's
heading to P,
    curvature kappa = 2 sin(alpha) / l,   w_z = v_x * kappa   (clipped to the command range)
The yaw-rate command is set after each step, so the policy sees it one step (20 ms) late.
The run records, per policy step, the distance along the course (world x, m) and the
router's weights, for the paper's plot of expert usage along a course.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from common.tasks import STUDENT
from cts.config import RunConfig
from cts.modules.cts_policy import CTSPolicy
from sim.env import Go1VecEnv
from sim.math_utils import quat_to_rot, yaw_of
from sim.terrain_map import build_course_map
from sim.terrains import TERRAIN_SPECS

# label of each course terrain ("descend" is the stairs pyramid: up, then down)
LABELS = {s.name: s.course_label or s.label for s in TERRAIN_SPECS}


def course_tiles(level: int) -> list[tuple[str, int]]:
    """The course at one difficulty level: flat start, the terrains with a place on it in
    that order (``TerrainSpec.course``: stairs, gaps, climb up and down, the unseen slope up
    and down and rough ground), flat run-out."""
    placed = sorted((s for s in TERRAIN_SPECS if s.course is not None), key=lambda s: s.course)
    middle = [s.name for s in placed]
    run_out = 1 if level == 0 else 0  # a second flat tile: another (terrain, level) pair
    return [("flat", level), *[(t, level) for t in middle], ("flat", run_out)]


def pure_pursuit_yaw_rate(
    xy: np.ndarray, yaw: np.ndarray, line_y: float, lookahead: float, vx: float, max_rate: float
) -> np.ndarray:
    """Yaw-rate commands [N] (rad/s) that steer robots at ``xy`` [N, 2] (m) with heading
    ``yaw`` [N] (rad) onto the line y = ``line_y`` followed in +x."""
    dy = line_y - xy[:, 1]
    alpha = np.arctan2(dy, lookahead) - yaw
    alpha = (alpha + np.pi) % (2 * np.pi) - np.pi
    distance = np.hypot(lookahead, dy)  # to the look-ahead point
    return np.clip(vx * 2.0 * np.sin(alpha) / distance, -max_rate, max_rate)


@dataclass
class CourseRun:
    distance: np.ndarray  # [T] world x along the course, m
    weights: np.ndarray  # [T, E] router weights
    segments: list[tuple[float, float, str]]  # (x start, x end, label), m
    completed: bool  # reached the end of the course


@torch.no_grad()
def run_course(
    cfg: RunConfig,
    policy: CTSPolicy,
    level: int = 2,
    vx: float = 0.75,
    lookahead: float = 1.0,
    seed: int = 0,
    max_seconds: float | None = None,
) -> CourseRun:
    """Walk the course once through the student path at ``vx`` m/s, for at most
    ``max_seconds`` of simulated time (default: 1.5 x the course length / ``vx``)."""
    tiles = course_tiles(level)
    course, segments = build_course_map(cfg.env.terrain, tiles, seed)
    length = segments[-1][1]
    limit = max_seconds if max_seconds is not None else 1.5 * length / vx
    sim = cfg.env.sim.model_copy(update={"episode_length_s": limit})
    env = Go1VecEnv(cfg.env.model_copy(update={"sim": sim}), seed=seed, num_envs=1,
                    terrain=course)  # fmt: skip
    env.assign(np.array([0]), 0, 0, STUDENT)
    env.fix_commands(np.array([[vx, 0.0, 0.0]], np.float32))
    obs = env.reset()
    line_y = float(course.spawns[0, 0, 1])
    max_rate = max(abs(r) for r in cfg.env.commands.velocity_wz)
    hidden = policy.initial_hidden(1)
    distance, weights = [], []
    completed = False
    while True:
        a = policy.act(obs, np.arange(1), hidden)
        hidden, mean, logits = a.hidden, a.mean, a.logits
        distance.append(float(env.qpos[0, 0]))
        weights.append(torch.softmax(logits, -1)[0].numpy())
        res = env.step(mean.numpy())
        if res.terminated[0] or res.timed_out[0]:
            break
        q = env.qpos
        if q[0, 0] >= length - 0.5:
            completed = True
            break
        yaw = yaw_of(quat_to_rot(q[:, 3:7]))
        env.commands[:, 2] = pure_pursuit_yaw_rate(q[:, 0:2], yaw, line_y, lookahead, vx,
                                                   max_rate)  # fmt: skip
        obs = res.obs
    labelled = [(a, b, LABELS[t]) for a, b, t in segments]
    return CourseRun(np.array(distance), np.stack(weights), labelled, completed)
