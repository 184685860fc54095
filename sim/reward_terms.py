"""The reward terms and their registry (the paper's table "MTRL Reward Weights by Terrain
Task", one entry per row).

Each term is a pure function ``(state, **params) -> [N] float32`` returning the raw,
unweighted value in its positive form (penalties are >= 0). ``REWARD_TERMS`` gives each term
its function, its signed weight (one for every training task, and by task name where a task
differs) and its parameters, as IsaacLab's ``RewardTermCfg(func, weight, params)`` does;
``sim.config.RewardConfig`` takes its defaults and its validation from the registry, and
``sim.rewards.RewardManager`` sums the weighted terms. A new term is one function here plus
one registry entry; a new training task takes every term's weight for all tasks unless an
entry names it. ``python -m sim.reward_terms`` prints the table in the form a run's YAML
holds it under ``env.rewards.terms`` (a test reads it back as the defaults).
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Annotated

import numpy as np
from pydantic import Field

from common.tasks import TRAIN_TASKS
from sim.terrains import TERRAIN_SPECS

# Parameter types: the config validates each parameter against its function's annotation.
Positive = Annotated[float, Field(gt=0)]
NonNegative = Annotated[float, Field(ge=0)]
Fraction = Annotated[float, Field(gt=0, le=1)]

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
    body_contact_force: np.ndarray  # [N, 13] |F| on trunk, 4 hips, 4 thighs, 4 calves, N
    foot_force: np.ndarray  # [N, 4, 3] world-frame contact force on each foot, N
    terminated: np.ndarray  # [N] bool, failure (not timeout)
    default_pose: np.ndarray  # [12] rad
    joint_lower: np.ndarray  # [12] hard lower limits, rad
    joint_upper: np.ndarray  # [12] hard upper limits, rad
    hip_ids: np.ndarray  # [4] int, abduction joint indices


def _f32(x: np.ndarray) -> np.ndarray:
    return np.asarray(x, dtype=_F32)


def _sum_sq(x: np.ndarray) -> np.ndarray:
    return _f32(np.einsum("ij,ij->i", x, x))


# --- task terms ----------------------------------------------------------------------------


def lin_vel_xy(s: RewardState, sigma: Positive) -> np.ndarray:
    """exp(-||c_xy - v_xy||^2 / sigma), base frame, sigma in (m/s)^2; in (0, 1]."""
    err = s.commands[:, :2] - s.lin_vel[:, :2]
    return _f32(np.exp(-_sum_sq(err) / sigma))


def ang_vel_z(s: RewardState, sigma: Positive) -> np.ndarray:
    """exp(-(c_wz - w_z)^2 / sigma), sigma in (rad/s)^2; in (0, 1]."""
    err = s.commands[:, 2] - s.ang_vel[:, 2]
    return _f32(np.exp(-np.square(err) / sigma))


def waypoint(s: RewardState, min_speed: Positive) -> np.ndarray:
    """min(d . v_xy_world, c_x) / max(c_x, min_speed), d = unit xy vector from base to waypoint.

    1 when moving straight at the waypoint at the commanded speed c_x (m/s) or faster;
    negative when moving away from it. The denominator is floored at ``min_speed`` (m/s) so
    that a near zero command does not turn a small backward speed into a huge penalty.
    """
    rel = s.waypoint[:, :2] - s.base_pos[:, :2]
    d = rel / (np.linalg.norm(rel, axis=1, keepdims=True) + 1e-5)
    speed = np.einsum("ij,ij->i", d, s.lin_vel_world[:, :2])
    cx = s.commands[:, 0]
    return _f32(np.minimum(speed, cx) / np.maximum(cx, min_speed))


# --- regularisation ------------------------------------------------------------------------


def lin_vel_z(s: RewardState) -> np.ndarray:
    """v_z^2, base frame, (m/s)^2."""
    return _f32(np.square(s.lin_vel[:, 2]))


def ang_vel_xy(s: RewardState) -> np.ndarray:
    """w_x^2 + w_y^2, base frame, (rad/s)^2."""
    return _sum_sq(s.ang_vel[:, :2])


def joint_limits(s: RewardState, soft_fraction: Fraction) -> np.ndarray:
    """Sum over joints of the distance (rad) beyond the soft limits.

    Soft limits span ``soft_fraction`` of the hard range, centred on its middle.
    """
    mid = 0.5 * (s.joint_lower + s.joint_upper)
    half = 0.5 * (s.joint_upper - s.joint_lower) * soft_fraction
    below = np.maximum((mid - half) - s.dof_pos, 0.0)
    above = np.maximum(s.dof_pos - (mid + half), 0.0)
    return _f32((below + above).sum(axis=1))


def joint_acc(s: RewardState) -> np.ndarray:
    """Sum of squared joint accelerations, (rad/s^2)^2."""
    return _sum_sq(s.dof_acc)


def torques(s: RewardState) -> np.ndarray:
    """Sum of squared joint torques, (N*m)^2."""
    return _sum_sq(s.torques)


def power(s: RewardState) -> np.ndarray:
    """Sum over joints of |tau * qdot|, W."""
    return _f32(np.abs(s.torques * s.dof_vel).sum(axis=1))


def action_rate(s: RewardState) -> np.ndarray:
    """Sum (a_t - a_{t-1})^2; 0 on the first step after reset."""
    out = _sum_sq(s.actions - s.last_actions)
    return np.where(s.episode_step < 1, _F32(0.0), out)


def action_smoothness(s: RewardState) -> np.ndarray:
    """Sum (a_t - 2 a_{t-1} + a_{t-2})^2; 0 on the first two steps after reset."""
    out = _sum_sq(s.actions - 2.0 * s.last_actions + s.last_last_actions)
    return np.where(s.episode_step < 2, _F32(0.0), out)


# --- stylistic terms -----------------------------------------------------------------------


def collision(s: RewardState, threshold: NonNegative) -> np.ndarray:
    """Number of non-foot bodies with contact force above ``threshold`` (N)."""
    return _f32((s.body_contact_force > threshold).sum(axis=1))


def hip_pos(s: RewardState) -> np.ndarray:
    """Sum over the abduction joints of (q - q_default)^2, rad^2."""
    dev = s.dof_pos[:, s.hip_ids] - s.default_pose[s.hip_ids]
    return _sum_sq(dev)


def feet_stumble(s: RewardState, ratio: Positive) -> np.ndarray:
    """Number of feet whose horizontal contact force exceeds ``ratio`` |F_z|."""
    f_xy = np.linalg.norm(s.foot_force[:, :, :2], axis=2)
    return _f32((f_xy > ratio * np.abs(s.foot_force[:, :, 2])).sum(axis=1))


def orientation(s: RewardState) -> np.ndarray:
    """g_x^2 + g_y^2 of the projected gravity (0 when upright)."""
    return _sum_sq(s.projected_gravity[:, :2])


def base_height(s: RewardState, target: Positive) -> np.ndarray:
    """(h - target)^2, h above the terrain under the base, target in m; m^2."""
    return _f32(np.square(s.base_height - target))


def termination(s: RewardState) -> np.ndarray:
    """1 where the episode ended by failure (not timeout), else 0."""
    return _f32(s.terminated)


@dataclass(frozen=True)
class RewardTerm:
    """One row of the reward table: the term's function, its signed weight for every
    training task (None is the paper's "--", the term does not apply) but those that
    ``tasks`` names (task name -> weight), and the keyword parameters its function takes."""

    func: Callable[..., np.ndarray]
    weight: float | None
    tasks: Mapping[str, float | None] = field(default_factory=lambda: MappingProxyType({}))
    params: Mapping[str, float] = field(default_factory=lambda: MappingProxyType({}))

    def per_task(self) -> dict[str, float | None]:
        """The weight of each training task, in ``TRAIN_TASKS`` order."""
        return {t: self.tasks.get(t, self.weight) for t in TRAIN_TASKS}


def _term(
    func: Callable[..., np.ndarray],
    weight: float | None,
    tasks: Mapping[str, float | None] | None = None,
    **params: float,
) -> RewardTerm:
    return RewardTerm(func, weight, MappingProxyType(dict(tasks or {})), MappingProxyType(params))


NA = None  # the paper's "--"
# the point-tracking tasks (walked as a course to waypoints): gap, climb up, climb down
_COURSES = tuple(s.name for s in TERRAIN_SPECS if s.train and s.point_tracking)

# Rows in the paper's order, named by their function: the weight most tasks share, then the
# tasks whose weight differs, then the function's parameters.
_TABLE = (
    # shared task components: velocity tracking, or the waypoint on the courses
    _term(lin_vel_xy, NA, {"flat": 2.0, "ascend": 1.5, "descend": 1.5}, sigma=0.25),
    _term(ang_vel_z, NA, {"flat": 1.0, "ascend": 0.75, "descend": 0.75}, sigma=0.25),
    _term(waypoint, NA, dict.fromkeys(_COURSES, 1.0), min_speed=0.1),
    # shared regularisation
    _term(lin_vel_z, -1.5, {"ascend": -0.25, "gap": -1.0, "climb_up": -0.25}),
    _term(ang_vel_xy, -0.05),
    _term(joint_limits, -2.0, soft_fraction=0.9),
    _term(joint_acc, -2.5e-7),
    _term(torques, -1.0e-4),
    _term(power, -2e-5),
    _term(action_rate, -0.01),
    _term(action_smoothness, -0.01),
    # task-specific stylistic terms
    _term(collision, -1.0, {"flat": -0.5}, threshold=0.1),
    _term(hip_pos, -0.05),
    _term(
        feet_stumble,
        -0.05,
        {"ascend": -0.2, "descend": -0.1, "climb_up": -0.2, "climb_down": -0.1},
        ratio=4.0,
    ),
    _term(orientation, NA, {"flat": -1.0}),
    _term(base_height, -10.0, target=0.30),
    _term(termination, -5.0, dict.fromkeys(_COURSES, -20.0)),
)
REWARD_TERMS: Mapping[str, RewardTerm] = MappingProxyType({t.func.__name__: t for t in _TABLE})


def _check_registry(terms: Mapping[str, RewardTerm]) -> None:
    """Each row names training tasks only and has exactly its function's parameters."""
    for name, term in terms.items():
        unknown = sorted(set(term.tasks) - set(TRAIN_TASKS))
        if unknown:
            raise ValueError(f"reward term {name!r}: {unknown} are not training tasks")
        takes = set(inspect.signature(term.func).parameters) - {"s"}
        if takes != set(term.params):
            raise ValueError(
                f"reward term {name!r}: parameters {sorted(term.params)}, its function takes "
                f"{sorted(takes)}"
            )


_check_registry(REWARD_TERMS)


def _number(x: float | None) -> str:
    """A weight or parameter as YAML reads it back as the same float (``null`` for None)."""
    if x is None:
        return "null"
    text = repr(float(x))
    mantissa, _, exponent = text.partition("e")
    if exponent and "." not in mantissa:  # YAML 1.1 reads 2e-05 as a string
        text = f"{mantissa}.0e{exponent}"
    return text


def table_yaml(indent: int = 6) -> str:
    """The registry as a run's YAML sets it under ``env.rewards.terms`` (the form
    ``sim.config.RewardTermConfig`` reads): one line per term, its weight for each training
    task and its parameters."""
    width = max(map(len, REWARD_TERMS)) + 1
    lines = []
    for name, term in REWARD_TERMS.items():
        weights = ", ".join(f"{t}: {_number(w)}" for t, w in term.per_task().items())
        entry = f"weights: {{{weights}}}"
        if term.params:
            params = ", ".join(f"{p}: {_number(v)}" for p, v in term.params.items())
            entry += f", params: {{{params}}}"
        lines.append(f"{' ' * indent}{name + ':':<{width}} {{{entry}}}")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    print(table_yaml(), end="")
