"""One iteration's rollout batch: everything PPO and distillation need, as torch tensors.

T policy steps of N envs. The critic inputs (proprio, privileged, heightmap, task) hold
T + 1 rows: row T is the observation after the last step, for the bootstrap value. The
student part covers the S env columns ``student_ids`` of student-group slots; their
depth and proprio history, the student latent z_s the actor used at act time, and the GRU
state at the rollout's start (for the distillation unroll).

``RolloutBatch``'s fields are the one table of the rollout: each names its dtype, its
leading axes (T, T1 = T + 1, N, S) and its trailing shape, and the batch's validation, the
wire specs of a rollout chunk (``rollout_specs``) and the learner's assembly of chunks
(``concat_envs``) are all read from it.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np
import torch

from common.config import RunConfig
from common.models.cts_policy import NUM_TASKS
from common.obs_spec import NUM_ACTIONS, obs_shapes
from common.wire import ArraySpec

_TORCH = {"float32": torch.float32, "int64": torch.int64, "bool": torch.bool}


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
    """The wire specs of a rollout chunk's arrays (dims T, T1, N, S), from the table."""
    shapes = trailing_shapes(cfg)
    out = {}
    for f in fields(RolloutBatch):
        m = f.metadata
        out[f.name] = ArraySpec(m["dtype"], (*m["axes"], *shapes.get(m["trailing"], ())))
    return out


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
