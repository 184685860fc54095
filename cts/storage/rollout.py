"""One iteration's rollout batch: everything PPO and distillation need, as torch tensors.

T policy steps of N envs. The critic inputs (proprio, privileged, heightmap, task) hold
T + 1 rows: row T is the observation after the last step, for the bootstrap value. The
student part covers the S env columns ``student_ids`` of student-group slots; their
depth and proprio history, the student latent z_s the actor used at act time, and the GRU
state at the rollout's start (for the distillation unroll).

``RolloutBatch``'s fields are the one table of the rollout: each names its dtype, its
leading axes (T, T1 = T + 1, N, S) and its trailing shape, and the batch's validation, the
wire specs of a rollout chunk (``rollout_specs``) and the learner's assembly of chunks
(``concat_envs``) are all read from it. ``rollout_bounds`` gives each numeric field the
range its values keep: what the env, the policy and the collector guarantee under the
config, and the ``cluster`` bounds where nothing does; a chunk outside them drops on arrival.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np
import torch

from common.wire import ArraySpec
from cts.config import RunConfig
from cts.modules.cts_policy import NUM_TASKS
from sim import go1
from sim.config import EnvConfig
from sim.obs_spec import ACTION_CLIP, NUM_ACTIONS, RUNAWAY_SPEED, obs_shapes
from sim.observations import proprio_noise_scale
from sim.rewards import RewardManager

_TORCH = {"float32": torch.float32, "int64": torch.int64, "bool": torch.bool}

# What the policy guarantees, mirrored here so that the learner need not build one (a test
# checks it against ``CTSPolicy``); the env's own are ``sim.obs_spec``'s:
ACTION_STD_RANGE = (1e-6, 1e6)  # the action distribution clamps its std to this
_SLACK = 1e-4  # relative and absolute, for float32 rounding at a derived bound


class BatchError(ValueError):
    """A rollout batch is malformed; the message names the field and the problem, and
    ``reason`` classifies it for drop counters: "shape", "dtype", "non_finite",
    "unknown_task", "student_columns" or "invalid" (any other rule)."""

    def __init__(self, message: str, reason: str = "invalid") -> None:
        super().__init__(message)
        self.reason = reason


def _col(dtype: str, axes: str, trailing: str | None = None) -> dict[str, Any]:
    """A rollout field's metadata: dtype, leading axes (space-separated) and the name of its
    trailing shape in ``trailing_shapes`` (None: no trailing dims)."""
    return {"dtype": dtype, "axes": tuple(axes.split()), "trailing": trailing}


def trailing_shapes(cfg: RunConfig) -> dict[str, tuple[int, ...]]:
    """Per-sample shapes of the rollout's fields under ``cfg``."""
    return {
        **obs_shapes(cfg.env),
        "action": (NUM_ACTIONS,),
        "latent": (cfg.policy.latent_dim,),
        "gru": (cfg.policy.gru_hidden,),
    }


@dataclass
class RolloutBatch:
    # fmt: off
    proprio: torch.Tensor = field(metadata=_col("float32", "T1 N", "proprio"))
    privileged: torch.Tensor = field(metadata=_col("float32", "T1 N", "privileged"))
    heightmap: torch.Tensor = field(metadata=_col("float32", "T1 N", "heightmap"))
    task: torch.Tensor = field(metadata=_col("int64", "T1 N"))  # training task ids
    student: torch.Tensor = field(metadata=_col("bool", "T N"))  # a student-group sample
    actions: torch.Tensor = field(metadata=_col("float32", "T N", "action"))
    log_prob: torch.Tensor = field(metadata=_col("float32", "T N"))  # behaviour policy's
    action_mean: torch.Tensor = field(metadata=_col("float32", "T N", "action"))  # ditto
    action_std: torch.Tensor = field(metadata=_col("float32", "T N", "action"))  # ditto
    rewards: torch.Tensor = field(metadata=_col("float32", "T N"))
    dones: torch.Tensor = field(metadata=_col("bool", "T N"))  # ended here (any reason)
    timeouts: torch.Tensor = field(metadata=_col("bool", "T N"))  # by the time limit
    student_ids: torch.Tensor = field(metadata=_col("int64", "S"))  # their env columns
    history: torch.Tensor = field(metadata=_col("float32", "T S", "proprio_history"))
    depth: torch.Tensor = field(metadata=_col("float32", "T S", "depth"))
    student_latent: torch.Tensor = field(metadata=_col("float32", "T S", "latent"))  # z_s
    hidden0: torch.Tensor = field(metadata=_col("float32", "S", "gru"))  # GRU state at t=0
    # fmt: on

    @property
    def num_steps(self) -> int:
        return self.actions.shape[0]

    @property
    def num_envs(self) -> int:
        return self.actions.shape[1]

    def to(self, device: torch.device | str) -> RolloutBatch:
        return RolloutBatch(**{f.name: getattr(self, f.name).to(device) for f in fields(self)})

    def validate(self, cfg: RunConfig) -> None:
        """Raise ``BatchError`` naming the first field whose shape, dtype or values are wrong
        (non-finite floats, task ids outside the training tasks, bad student columns)."""
        t, n = self.actions.shape[:2]
        s = self.student_ids.shape[0]
        dims = rollout_dims(t, n, s)
        for name, spec in rollout_specs(cfg).items():
            x = getattr(self, name)
            shape = spec.resolve(dims)
            if tuple(x.shape) != shape:
                raise BatchError(f"{name}: shape {tuple(x.shape)}, expected {shape}", "shape")
            if x.dtype != _TORCH[spec.dtype]:
                raise BatchError(f"{name}: dtype {x.dtype}, expected {_TORCH[spec.dtype]}", "dtype")
            if x.dtype.is_floating_point and not torch.isfinite(x).all():
                bad = int((~torch.isfinite(x)).sum())
                raise BatchError(f"{name}: {bad} non-finite values", "non_finite")
        if ((self.task < 0) | (self.task >= NUM_TASKS)).any():
            bad = self.task[(self.task < 0) | (self.task >= NUM_TASKS)].unique().tolist()
            raise BatchError(
                f"task: ids {bad} are not training tasks (0..{NUM_TASKS - 1})", "unknown_task"
            )
        if s and ((self.student_ids < 0) | (self.student_ids >= n)).any():
            raise BatchError(f"student_ids: outside the {n} env columns", "student_columns")
        if s != int(torch.unique(self.student_ids).numel()):
            raise BatchError("student_ids: repeated env columns", "student_columns")
        others = torch.ones(n, dtype=torch.bool, device=self.student.device)
        others[self.student_ids] = False
        if self.student[:, others].any():
            raise BatchError(
                "student: student-group samples outside the student_ids columns", "student_columns"
            )
        if (self.timeouts & ~self.dones).any():
            raise BatchError("timeouts: a timed-out step must also be done")
        if (self.action_std <= 0).any():
            raise BatchError("action_std: must be positive")


def rollout_dims(steps: int, envs: int, students: int) -> dict[str, int]:
    """The sizes of the table's axes: T steps, T1 = T + 1 rows, N envs, S student columns."""
    return {"T": steps, "T1": steps + 1, "N": envs, "S": students}


def rollout_specs(cfg: RunConfig) -> dict[str, ArraySpec]:
    """The wire specs of a rollout chunk's arrays (dims T, T1, N, S), from the table, with
    their value bounds (``rollout_bounds``)."""
    shapes = trailing_shapes(cfg)
    bounds = rollout_bounds(cfg)
    out = {}
    for f in fields(RolloutBatch):
        m = f.metadata
        shape = (*m["axes"], *shapes.get(m["trailing"], ()))
        out[f.name] = ArraySpec(m["dtype"], shape, *bounds.get(f.name, (None, None)))
    return out


Bounds = tuple[float | None, float | str | None]


def rollout_bounds(cfg: RunConfig) -> dict[str, Bounds]:
    """Inclusive (low, high) value bounds of the numeric rollout fields under ``cfg`` (None:
    no bound on that side; the bool fields have none). Observations, action std, log-probs
    from above, GRU states and the reward floor are what the env, the policy and the
    collector guarantee; rewards from above, log-probs from below, actions, action means,
    student latents and contact forces take the ``cluster`` bounds; student columns are
    indices of the chunk's envs (``N``)."""
    c = cfg.cluster
    obs = _symmetric(_proprio_bound(cfg.env))
    policy = _symmetric(c.max_abs_policy_output, slack=0.0)
    o = cfg.env.observations
    hm_noise = max(n.heightmap * n.enabled for n in (o.noise_teacher, o.noise_student))
    log_std_min = math.log(ACTION_STD_RANGE[0])
    max_log_prob = NUM_ACTIONS * (-log_std_min - 0.5 * math.log(2 * math.pi))
    return {
        "proprio": obs,
        "privileged": _symmetric(_privileged_bound(cfg.env, c.max_contact_force)),
        "heightmap": _symmetric((o.heightmap_clip + hm_noise) * abs(o.heightmap_scale)),
        "task": (0, NUM_TASKS - 1),  # training tasks only
        "actions": policy,
        "log_prob": (c.min_log_prob, _loose(max_log_prob)),  # the density's peak at std_min
        "action_mean": policy,
        "action_std": ACTION_STD_RANGE,  # exact: compared in float32
        "rewards": (_reward_floor(cfg.env, c.max_abs_reward), c.max_abs_reward),
        "student_ids": (0, "N"),  # env columns of the chunk
        "history": obs,
        "depth": _symmetric(0.5),  # clipped to [near, far], mapped to [-0.5, 0.5]
        "student_latent": policy,
        "hidden0": _symmetric(1.0),  # a GRU state from zeros stays within tanh's range
    }


def _loose(x: float, slack: float = _SLACK) -> float:
    return x + slack * (abs(x) + 1.0)


def _symmetric(x: float, slack: float = _SLACK) -> Bounds:
    return -_loose(x, slack), _loose(x, slack)


def _proprio_bound(env: EnvConfig) -> float:
    """The largest |value| of o^p (and of its history) the env can observe."""
    o, c = env.observations, env.commands
    ranges = (c.velocity_vx, c.velocity_vy, c.velocity_wz, c.point_vx)
    pose = np.asarray(env.robot.default_pose, np.float32)
    joint = max(np.abs(go1.JOINT_LOWER - pose).max(), np.abs(go1.JOINT_UPPER - pose).max())
    noise = max(proprio_noise_scale(n, o).max() for n in (o.noise_teacher, o.noise_student))
    return float(noise) + max(
        max(abs(x) for r in ranges for x in r),  # velocity commands, m/s and rad/s
        RUNAWAY_SPEED * abs(o.ang_vel_scale),  # base angular velocity
        1.0,  # projected gravity, a unit vector
        (float(joint) + math.pi) * abs(o.dof_pos_scale),  # q - q0: range, pi for soft limits
        RUNAWAY_SPEED * abs(o.dof_vel_scale),  # joint velocities
        ACTION_CLIP,  # the last actions, as clipped
    )


def _privileged_bound(env: EnvConfig, max_contact_force: float) -> float:
    """The largest |value| of e the env can observe (contact forces: as configured)."""
    dr, rob = env.domain_rand, env.robot
    on = dr.enabled

    def top(r: tuple[float, float]) -> float:
        return max(abs(r[0]), abs(r[1])) if on else 1.0

    return max(
        math.sqrt(3) * (RUNAWAY_SPEED + (dr.push_velocity if on else 0.0)),  # base velocity
        max_contact_force,  # foot contact force norms, N
        float(go1.TORQUE_LIMIT.max()),  # torques, clipped to the motor limits
        2 * RUNAWAY_SPEED / env.sim.policy_dt,  # joint accelerations, rad/s^2
        go1.TOTAL_MASS + (max(abs(m) for m in dr.added_mass) if on else 0.0),  # kg
        rob.kp * top(dr.kp_scale),  # stiffness
        rob.kd * top(dr.kd_scale),  # damping
    )


def _reward_floor(env: EnvConfig, max_abs_reward: float) -> float:
    """The lowest per-step reward: with ``only_positive_rewards`` the sum of every term but
    termination is clipped at 0, and the termination penalty is the most it can go below."""
    if not env.rewards.only_positive_rewards:
        return -max_abs_reward
    m = RewardManager(env.rewards, env.sim.policy_dt)
    if "termination" not in m.term_names:
        return -_loose(0.0)
    return -_loose(max(0.0, -float(m.weights[:, m.term_names.index("termination")].min())))


def concat_envs(parts: list[RolloutBatch]) -> RolloutBatch:
    """Batches side by side along their env axes (N, or S for the student part), the
    student columns offset by the envs before them."""
    offsets = np.cumsum([0] + [b.num_envs for b in parts[:-1]])
    out = {}
    for f in fields(RolloutBatch):
        axes = f.metadata["axes"]
        axis = axes.index("N") if "N" in axes else axes.index("S")
        tensors = [getattr(b, f.name) for b in parts]
        if f.name == "student_ids":
            tensors = [x + int(o) for x, o in zip(tensors, offsets, strict=True)]
        out[f.name] = torch.cat(tensors, dim=axis)
    return RolloutBatch(**out)
