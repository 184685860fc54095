"""Task-dependent velocity commands and waypoints for the point-tracking tasks.

Velocity tasks sample (v_x, v_y) uniformly over the broad ranges and a world heading; their
yaw-rate command follows the heading, ``w_z = clip(k * (heading - yaw), w_z range)``
(legged_gym's and IsaacLab's heading commands, within the paper's w_z range), so a robot
that follows its commands walks straight in one world direction between resamplings.
Point-tracking tasks (gap, climb up, climb down) sample forward v_x only, the others 0
(paper appendix, "Task-Dependent Commands"). Evaluation terrains are driven with forward
commands too. Which terrain is which is its registry entry's ``point_tracking``
(``sim.terrains``).
"""

from __future__ import annotations

import numpy as np

from sim.config import CommandConfig
from sim.terrains import TERRAIN_SPECS

_POINT_IDS = np.array([i for i, s in enumerate(TERRAIN_SPECS) if s.point_tracking])


def is_point_task(task_ids: np.ndarray) -> np.ndarray:
    """True where the terrain is walked as a course to waypoints (point tracking)."""
    return np.isin(task_ids, _POINT_IDS)


def sample_commands(
    task_ids: np.ndarray, cfg: CommandConfig, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Commands [N, 3] = (v_x m/s, v_y m/s, w_z rad/s) and world headings [N] (rad) for envs
    of the given tasks; w_z is 0 until ``heading_yaw_rate`` sets it (velocity tasks), and
    stays 0 on point-tracking tasks."""
    n = task_ids.shape[0]
    cmd = np.zeros((n, 3), np.float32)
    cmd[:, 0] = rng.uniform(*cfg.velocity_vx, n)
    cmd[:, 1] = rng.uniform(*cfg.velocity_vy, n)
    heading = rng.uniform(-np.pi, np.pi, n).astype(np.float32)
    point = is_point_task(task_ids)
    cmd[point, 0] = rng.uniform(*cfg.point_vx, int(point.sum()))
    cmd[point, 1] = 0.0
    return cmd, heading


def heading_yaw_rate(heading: np.ndarray, yaw: np.ndarray, cfg: CommandConfig) -> np.ndarray:
    """Yaw-rate commands [N] (rad/s) turning robots of yaw [N] towards ``heading`` [N] (rad):
    ``clip(heading_stiffness * wrap(heading - yaw), velocity_wz)``."""
    error = (heading - yaw + np.pi) % (2 * np.pi) - np.pi
    return np.clip(cfg.heading_stiffness * error, *cfg.velocity_wz).astype(np.float32)


class WaypointTracker:
    """Per-env list of course waypoints [N, K, 3] (padded) and the index of the current one."""

    def __init__(self, num_envs: int, max_waypoints: int, radius: float) -> None:
        self.points = np.zeros((num_envs, max_waypoints, 3), np.float32)
        self.count = np.ones(num_envs, np.int64)
        self.current = np.zeros(num_envs, np.int64)
        self.goal_reached = np.zeros(num_envs, bool)
        self.radius = radius
        self._rows = np.arange(num_envs)

    def reset(self, ids: np.ndarray, waypoints: list[np.ndarray]) -> None:
        for i, wp in zip(ids.tolist(), waypoints, strict=True):
            k = min(len(wp), self.points.shape[1])
            self.points[i, :k] = wp[:k]
            self.points[i, k:] = wp[k - 1]
            self.count[i] = k
        self.current[ids] = 0
        self.goal_reached[ids] = False

    def target(self) -> np.ndarray:
        """World position [N, 3] of each env's current waypoint."""
        return self.points[self._rows, self.current]

    def update(self, base_xy: np.ndarray) -> None:
        """Advance envs whose base [N, 2] is within ``radius`` of their current waypoint or
        has passed its x (courses run along +x): a robot walking straight off the
        centreline passes its waypoints without touching them, and must not then be asked
        to turn back."""
        target = self.target()[:, :2]
        dist = np.linalg.norm(target - base_xy, axis=1)
        reached = (dist < self.radius) | (base_xy[:, 0] >= target[:, 0])
        final = reached & (self.current == self.count - 1)
        self.goal_reached |= final
        self.current[reached & ~final] += 1
