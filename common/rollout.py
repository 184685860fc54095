"""One iteration's rollout batch: everything PPO and distillation need, as torch tensors.

T policy steps of N envs. The critic inputs (proprio, privileged, heightmap, task) hold
T + 1 rows: row T is the observation after the last step, for the bootstrap value. The
student part covers the S env columns ``student_ids`` of student-group slots; their
depth and proprio history, the student latent z_s the actor used at act time, and the GRU
state at the rollout's start (for the distillation unroll).
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch

from common.config import RunConfig
from common.models.cts_policy import NUM_TASKS
from common.obs_spec import NUM_ACTIONS, obs_shapes


class BatchError(ValueError):
    """A rollout batch is malformed; the message names the field and the problem, and
    ``reason`` classifies it for drop counters: "shape", "dtype", "non_finite",
    "unknown_task", "student_columns" or "invalid" (any other rule)."""

    def __init__(self, message: str, reason: str = "invalid") -> None:
        super().__init__(message)
        self.reason = reason


@dataclass
class RolloutBatch:
    proprio: torch.Tensor  # [T + 1, N, 45]
    privileged: torch.Tensor  # [T + 1, N, 56]
    heightmap: torch.Tensor  # [T + 1, N, 187]
    task: torch.Tensor  # [T + 1, N] int64, training task ids
    student: torch.Tensor  # [T, N] bool, student-group sample
    actions: torch.Tensor  # [T, N, 12]
    log_prob: torch.Tensor  # [T, N], of the behaviour policy
    action_mean: torch.Tensor  # [T, N, 12], of the behaviour policy
    action_std: torch.Tensor  # [T, N, 12], of the behaviour policy
    rewards: torch.Tensor  # [T, N]
    dones: torch.Tensor  # [T, N] bool, episode ended at this step (any reason)
    timeouts: torch.Tensor  # [T, N] bool, ended by the time limit (bootstrapped)
    student_ids: torch.Tensor  # [S] int64, env columns of the student slots
    history: torch.Tensor  # [T, S, H, 45]
    depth: torch.Tensor  # [T, S, 48, 64]
    student_latent: torch.Tensor  # [T, S, latent], z_s at act time
    hidden0: torch.Tensor  # [S, G], GRU state at the rollout's start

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
        shapes = obs_shapes(cfg.env)
        want = {
            "proprio": (t + 1, n, *shapes["proprio"]),
            "privileged": (t + 1, n, *shapes["privileged"]),
            "heightmap": (t + 1, n, *shapes["heightmap"]),
            "task": (t + 1, n),
            "student": (t, n),
            "actions": (t, n, NUM_ACTIONS),
            "log_prob": (t, n),
            "action_mean": (t, n, NUM_ACTIONS),
            "action_std": (t, n, NUM_ACTIONS),
            "rewards": (t, n),
            "dones": (t, n),
            "timeouts": (t, n),
            "student_ids": (s,),
            "history": (t, s, *shapes["proprio_history"]),
            "depth": (t, s, *shapes["depth"]),
            "student_latent": (t, s, cfg.policy.latent_dim),
            "hidden0": (s, cfg.policy.gru_hidden),
        }
        ints = {"task": torch.int64, "student_ids": torch.int64}
        bools = ("student", "dones", "timeouts")
        for name, shape in want.items():
            x = getattr(self, name)
            if tuple(x.shape) != shape:
                raise BatchError(f"{name}: shape {tuple(x.shape)}, expected {shape}", "shape")
            if name in ints and x.dtype != ints[name]:
                raise BatchError(f"{name}: dtype {x.dtype}, expected {ints[name]}", "dtype")
            if name in bools and x.dtype != torch.bool:
                raise BatchError(f"{name}: dtype {x.dtype}, expected torch.bool", "dtype")
            if name not in ints and name not in bools:
                if x.dtype != torch.float32:
                    raise BatchError(f"{name}: dtype {x.dtype}, expected torch.float32", "dtype")
                if not torch.isfinite(x).all():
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
