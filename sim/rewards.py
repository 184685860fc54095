"""Reward terms and the per-task reward manager.

Each term is a pure function ``(state, cfg) -> [N] float32`` returning the raw,
unweighted value in its positive form (penalties are >= 0); the signed weights come from
``RewardConfig.weights`` (the paper's table "MTRL Reward Weights by Terrain Task"), one
column per training task. ``RewardManager`` picks each env's column by its task id and sums
the weighted terms, in the style of IsaacLab's manager-based reward.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from common.config import TERRAINS, TRAIN_TASKS, RewardConfig

_F32 = np.float32


@dataclass
class RewardState:
    """Simulator quantities the reward terms read, batched over N envs (float32 unless noted)."""

    commands: np.ndarray  # [N, 3] (v_x m/s, v_y m/s, w_z rad/s) command, base frame
    lin_vel: np.ndarray  # [N, 3] base linear velocity, base frame, m/s
    ang_vel: np.ndarray  # [N, 3] base angular velocity, base frame, rad/s
    lin_vel_world: np.ndarray  # [N, 3] base linear velocity, world frame, m/s
    base_pos: np.ndarray  # [N, 3] base position, world, m
    waypoint: np.ndarray  # [N, 3] current waypoint, world, m
    projected_gravity: np.ndarray  # [N, 3] unit gravity in the base frame
    dof_pos: np.ndarray  # [N, 12] joint positions, rad
    dof_vel: np.ndarray  # [N, 12] joint velocities, rad/s
    dof_acc: np.ndarray  # [N, 12] joint accelerations, rad/s^2
    torques: np.ndarray  # [N, 12] joint torques, N*m
    actions: np.ndarray  # [N, 12] a_t
    last_actions: np.ndarray  # [N, 12] a_{t-1}
    last_last_actions: np.ndarray  # [N, 12] a_{t-2}
    episode_step: np.ndarray  # [N] int, policy steps since reset (0 on the first step)
    base_height: np.ndarray  # [N] base height above the terrain under it, m
    body_contact_force: np.ndarray  # [N, 9] |F| on trunk + 4 thighs + 4 calves, N
    foot_force: np.ndarray  # [N, 4, 3] world-frame contact force on each foot, N
    terminated: np.ndarray  # [N] bool, failure (not timeout)
    default_pose: np.ndarray  # [12] rad
    joint_lower: np.ndarray  # [12] hard lower limits, rad
    joint_upper: np.ndarray  # [12] hard upper limits, rad
    hip_ids: np.ndarray  # [4] int, abduction joint indices


WAYPOINT_MIN_SPEED = 0.1  # m/s, floor of the waypoint term's denominator


def _f32(x: np.ndarray) -> np.ndarray:
    return np.asarray(x, dtype=_F32)


def _sum_sq(x: np.ndarray) -> np.ndarray:
    return _f32(np.einsum("ij,ij->i", x, x))


# --- task terms ----------------------------------------------------------------------------


def lin_vel_xy(s: RewardState, cfg: RewardConfig) -> np.ndarray:
    """exp(-||c_xy - v_xy||^2 / sigma), base frame; in (0, 1]."""
    err = s.commands[:, :2] - s.lin_vel[:, :2]
    return _f32(np.exp(-_sum_sq(err) / cfg.tracking_sigma))


def ang_vel_z(s: RewardState, cfg: RewardConfig) -> np.ndarray:
    """exp(-(c_wz - w_z)^2 / sigma); in (0, 1]."""
    err = s.commands[:, 2] - s.ang_vel[:, 2]
    return _f32(np.exp(-np.square(err) / cfg.tracking_sigma))


def waypoint(s: RewardState, cfg: RewardConfig) -> np.ndarray:
    """min(d . v_xy_world, c_x) / max(c_x, 0.1), d = unit xy vector from base to waypoint.

    1 when moving straight at the waypoint at the commanded speed c_x (m/s) or faster;
    negative when moving away from it. The denominator is floored at 0.1 m/s so that a near
    zero command does not turn a small backward speed into a huge penalty.
    """
    rel = s.waypoint[:, :2] - s.base_pos[:, :2]
    d = rel / (np.linalg.norm(rel, axis=1, keepdims=True) + 1e-5)
    speed = np.einsum("ij,ij->i", d, s.lin_vel_world[:, :2])
    cx = s.commands[:, 0]
    return _f32(np.minimum(speed, cx) / np.maximum(cx, WAYPOINT_MIN_SPEED))


# --- regularisation ------------------------------------------------------------------------


def lin_vel_z(s: RewardState, cfg: RewardConfig) -> np.ndarray:
    """v_z^2, base frame, (m/s)^2."""
    return _f32(np.square(s.lin_vel[:, 2]))


def ang_vel_xy(s: RewardState, cfg: RewardConfig) -> np.ndarray:
    """w_x^2 + w_y^2, base frame, (rad/s)^2."""
    return _sum_sq(s.ang_vel[:, :2])


def joint_limits(s: RewardState, cfg: RewardConfig) -> np.ndarray:
    """Sum over joints of the distance (rad) beyond the soft limits.

    Soft limits span ``soft_joint_limit`` of the hard range, centred on its middle.
    """
    mid = 0.5 * (s.joint_lower + s.joint_upper)
    half = 0.5 * (s.joint_upper - s.joint_lower) * cfg.soft_joint_limit
    below = np.maximum((mid - half) - s.dof_pos, 0.0)
    above = np.maximum(s.dof_pos - (mid + half), 0.0)
    return _f32((below + above).sum(axis=1))


def joint_acc(s: RewardState, cfg: RewardConfig) -> np.ndarray:
    """Sum of squared joint accelerations, (rad/s^2)^2."""
    return _sum_sq(s.dof_acc)


def torques(s: RewardState, cfg: RewardConfig) -> np.ndarray:
    """Sum of squared joint torques, (N*m)^2."""
    return _sum_sq(s.torques)


def power(s: RewardState, cfg: RewardConfig) -> np.ndarray:
    """Sum over joints of |tau * qdot|, W."""
    return _f32(np.abs(s.torques * s.dof_vel).sum(axis=1))


def action_rate(s: RewardState, cfg: RewardConfig) -> np.ndarray:
    """Sum (a_t - a_{t-1})^2; 0 on the first step after reset."""
    out = _sum_sq(s.actions - s.last_actions)
    return np.where(s.episode_step < 1, _F32(0.0), out)


def action_smoothness(s: RewardState, cfg: RewardConfig) -> np.ndarray:
    """Sum (a_t - 2 a_{t-1} + a_{t-2})^2; 0 on the first two steps after reset."""
    out = _sum_sq(s.actions - 2.0 * s.last_actions + s.last_last_actions)
    return np.where(s.episode_step < 2, _F32(0.0), out)


# --- stylistic terms -----------------------------------------------------------------------


def collision(s: RewardState, cfg: RewardConfig) -> np.ndarray:
    """Number of non-foot bodies with contact force above ``contact_force_threshold`` (N)."""
    return _f32((s.body_contact_force > cfg.contact_force_threshold).sum(axis=1))


def hip_pos(s: RewardState, cfg: RewardConfig) -> np.ndarray:
    """Sum over the abduction joints of (q - q_default)^2, rad^2."""
    dev = s.dof_pos[:, s.hip_ids] - s.default_pose[s.hip_ids]
    return _sum_sq(dev)


def feet_stumble(s: RewardState, cfg: RewardConfig) -> np.ndarray:
    """Number of feet whose horizontal contact force exceeds 4 |F_z|."""
    f_xy = np.linalg.norm(s.foot_force[:, :, :2], axis=2)
    return _f32((f_xy > 4.0 * np.abs(s.foot_force[:, :, 2])).sum(axis=1))


def orientation(s: RewardState, cfg: RewardConfig) -> np.ndarray:
    """g_x^2 + g_y^2 of the projected gravity (0 when upright)."""
    return _sum_sq(s.projected_gravity[:, :2])


def base_height(s: RewardState, cfg: RewardConfig) -> np.ndarray:
    """(h - base_height_target)^2, h above the terrain under the base, m^2."""
    return _f32(np.square(s.base_height - cfg.base_height_target))


def termination(s: RewardState, cfg: RewardConfig) -> np.ndarray:
    """1 where the episode ended by failure (not timeout), else 0."""
    return _f32(s.terminated)


RewardTerm = Callable[[RewardState, RewardConfig], np.ndarray]

TERMS: dict[str, RewardTerm] = {
    "lin_vel_xy": lin_vel_xy,
    "ang_vel_z": ang_vel_z,
    "waypoint": waypoint,
    "lin_vel_z": lin_vel_z,
    "ang_vel_xy": ang_vel_xy,
    "joint_limits": joint_limits,
    "joint_acc": joint_acc,
    "torques": torques,
    "power": power,
    "action_rate": action_rate,
    "action_smoothness": action_smoothness,
    "collision": collision,
    "hip_pos": hip_pos,
    "feet_stumble": feet_stumble,
    "orientation": orientation,
    "base_height": base_height,
    "termination": termination,
}


class RewardManager:
    """Weighted sum of the reward terms, with one weight column per training task.

    ``weights`` is ``[len(TRAIN_TASKS), len(term_names)]``; "--" entries (None) and terms
    missing from the config are 0. With ``shared_reward`` every task uses the Flat row; with
    ``scale_by_dt`` every weight is multiplied by ``policy_dt`` (s). Terms whose weight is 0
    for every task are not computed and do not appear in ``term_names``. Evaluation terrains
    (ids >= len(TRAIN_TASKS)) use the Flat row. With ``only_positive_rewards`` (legged_gym's
    remedy) the sum of every term but ``termination`` is clipped at 0 each step and the
    termination penalty is added after the clip, so that ending an episode early never
    beats living through it; the per-term contributions are reported unclipped.
    """

    def __init__(self, cfg: RewardConfig, policy_dt: float) -> None:
        if policy_dt <= 0:
            raise ValueError(f"policy_dt must be positive, got {policy_dt}")
        self.cfg = cfg
        n_tasks = len(TRAIN_TASKS)
        full = np.zeros((n_tasks, len(TERMS)), dtype=np.float64)
        for j, name in enumerate(TERMS):
            row = cfg.weights.get(name)
            if row is not None:
                full[:, j] = [0.0 if w is None else w for w in row]
        if cfg.shared_reward:
            full[:] = full[TRAIN_TASKS.index("flat")]
        if cfg.scale_by_dt:
            full *= policy_dt
        active = np.flatnonzero(np.any(full != 0.0, axis=0))
        names = list(TERMS)
        self._names: tuple[str, ...] = tuple(names[j] for j in active)
        self._fns: tuple[RewardTerm, ...] = tuple(TERMS[n] for n in self._names)
        self._W = full[:, active].astype(_F32)
        # One row per terrain id: training tasks use their own row, evaluation terrains Flat.
        flat = self._W[TRAIN_TASKS.index("flat")]
        extra = np.repeat(flat[None], len(TERRAINS) - n_tasks, axis=0)
        self._W_terrain = np.concatenate([self._W, extra], axis=0)

    @property
    def term_names(self) -> tuple[str, ...]:
        """Names of the computed terms, in table order (columns of ``weights``)."""
        return self._names

    def tracking_fraction(self, task: int, returns: dict[str, float], length: int) -> float:
        """An episode's tracking return as a fraction of its maximum (weight x ``length``
        steps): the ``lin_vel_xy`` term, or ``waypoint`` where the task weighs it more (the
        point-tracking tasks); 1 = perfect tracking, NaN when the task weighs neither or the
        episode has no steps. ``returns`` are the episode's weighted returns per term."""
        row = self._W_terrain[task]
        best, weight = None, 0.0
        for name in ("lin_vel_xy", "waypoint"):
            if name in self._names and row[self._names.index(name)] > weight:
                best, weight = name, float(row[self._names.index(name)])
        if best is None or length <= 0:
            return float("nan")
        return returns.get(best, 0.0) / (weight * length)

    @property
    def weights(self) -> np.ndarray:
        """Copy of the weight matrix ``[len(TRAIN_TASKS), len(term_names)]`` float32."""
        return self._W.copy()

    def compute(
        self, state: RewardState, task_ids: np.ndarray
    ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Total reward ``[N]`` float32 and each term's weighted contribution ``[N]``.

        ``task_ids`` ``[N]`` int are terrain ids into ``TERRAINS``.
        """
        ids = np.asarray(task_ids)
        if ids.ndim != 1 or not np.issubdtype(ids.dtype, np.integer):
            raise ValueError(
                f"task_ids must be a 1-D integer array, got shape {ids.shape} dtype {ids.dtype}"
            )
        if ids.size and (ids.min() < 0 or ids.max() >= len(TERRAINS)):
            bad = np.unique(ids[(ids < 0) | (ids >= len(TERRAINS))])
            raise ValueError(
                f"task ids {bad.tolist()} outside 0..{len(TERRAINS) - 1} (terrains {TERRAINS})"
            )
        w = self._W_terrain[ids]  # [N, T]
        total = np.zeros(ids.shape[0], dtype=_F32)
        parts: dict[str, np.ndarray] = {}
        for j, (name, fn) in enumerate(zip(self._names, self._fns, strict=True)):
            c = w[:, j] * fn(state, self.cfg)
            parts[name] = c
            if name != "termination":
                total += c
        if self.cfg.only_positive_rewards:
            total = np.maximum(total, _F32(0.0))
        if "termination" in parts:
            total += parts["termination"]
        return total, parts
