"""Rollout collection: T policy steps of a batched env with the CTS-MoE policy.

Used by the in-process trainer and by the actor service. Teacher-group envs act through the
teacher encoder, student-group envs through the student encoder and its GRU, whose state is
kept per env and zeroed when an episode ends. An env slot may change group at a reset in
the middle of a rollout; the batch's student columns are every column that was a student
env at some step, and its student rows are zeros (and not student samples) elsewhere.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from common.messages import EpisodeSummary
from common.tasks import STUDENT, TRAIN_TASKS
from cts.modules.cts_policy import CTSPolicy
from cts.storage.rollout import RolloutBatch
from sim.env import EpisodeOutcome, Go1VecEnv
from sim.observations import Observations


@dataclass
class RolloutInfo:
    """What the envs did during one rollout."""

    seconds: float = 0.0
    outcomes: list[EpisodeOutcome] = field(default_factory=list)

    @property
    def episode_lengths(self) -> list[int]:
        return [o.length for o in self.outcomes]

    @property
    def successes(self) -> int:
        return sum(o.success for o in self.outcomes)

    def summaries(self) -> list[EpisodeSummary]:
        """The finished training-task episodes as the learner reports them."""
        return [
            EpisodeSummary(task=o.task, length=o.length, ret=o.total_return)
            for o in self.outcomes
            if o.task < len(TRAIN_TASKS)
        ]


class RolloutCollector:
    """Steps ``env`` with ``policy`` and packs T steps at a time into a ``RolloutBatch``."""

    def __init__(
        self, env: Go1VecEnv, policy: CTSPolicy, steps: int, device: torch.device | str
    ) -> None:
        self.env, self.policy, self.steps = env, policy, steps
        self.device = torch.device(device)
        self.obs = env.reset()
        self.hidden = policy.initial_hidden(env.num_envs, self.device)

    def reset(self) -> None:
        """Start every env's episode anew (e.g. after new assignments)."""
        self.obs = self.env.reset()
        self.hidden.zero_()

    def _tensor(self, a: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(a, device=self.device)

    def _obs(self, obs: Observations) -> dict[str, torch.Tensor]:
        t = self._tensor
        return {
            "proprio": t(obs.proprio), "privileged": t(obs.privileged),
            "heightmap": t(obs.heightmap), "task": t(obs.task_id),
        }  # fmt: skip

    @torch.no_grad()
    def collect(
        self, between_steps: Callable[[], None] | None = None
    ) -> tuple[RolloutBatch, RolloutInfo]:
        """T policy steps of every env; ``between_steps`` runs before each step (e.g. to
        swap in new weights, never in the middle of one)."""
        t0 = time.perf_counter()
        p, n = self.policy, self.env.num_envs
        rows: dict[str, list[torch.Tensor]] = {}
        students: list[tuple[np.ndarray, torch.Tensor, torch.Tensor, torch.Tensor]] = []
        hidden0 = self.hidden.clone()
        info = RolloutInfo()
        for _ in range(self.steps):
            if between_steps is not None:
                between_steps()
            obs = self.obs
            cols = np.flatnonzero(obs.group == STUDENT)
            sid = self._tensor(cols)
            a = p.act(obs, cols, self.hidden[sid])
            self.hidden[sid] = a.hidden
            for k in ("proprio", "privileged", "heightmap", "task"):
                rows.setdefault(k, []).append(getattr(a, k))
            students.append((cols, a.history, a.depth, a.student_latent))
            mean = a.mean
            p.distribution.update(mean)
            actions = p.distribution.sample()
            res = self.env.step(actions.cpu().numpy())
            done = res.terminated | res.timed_out
            self.hidden[self._tensor(done)] = 0.0
            step = {
                "student": self._tensor(obs.group == STUDENT),
                "actions": actions,
                "log_prob": p.distribution.log_prob(actions),
                "action_mean": mean,
                "action_std": p.distribution.std,
                "rewards": self._tensor(res.reward),
                "dones": self._tensor(done),
                "timeouts": self._tensor(res.timed_out),
            }
            for k, v in step.items():
                rows.setdefault(k, []).append(v)
            info.outcomes.extend(res.outcomes)
            self.obs = res.obs
        for k, v in self._obs(self.obs).items():
            rows[k].append(v)
        batch = RolloutBatch(
            **{k: torch.stack(v) for k, v in rows.items()},
            **self._student_part(students, hidden0, n),
        )
        info.seconds = time.perf_counter() - t0
        return batch, info

    def _student_part(
        self,
        students: list[tuple[np.ndarray, torch.Tensor, torch.Tensor, torch.Tensor]],
        hidden0: torch.Tensor,
        n: int,
    ) -> dict[str, torch.Tensor]:
        """The student columns (every column that was a student at some step) and their
        [T, S, ...] rows, zeros where a column was not a student."""
        union = np.unique(np.concatenate([c for c, *_ in students]))
        pos = np.full(n, -1)
        pos[union] = np.arange(union.size)
        t, s = len(students), union.size
        _, hist0, depth0, z0 = students[0]
        out = {
            "history": hist0.new_zeros(t, s, *hist0.shape[1:]),
            "depth": depth0.new_zeros(t, s, *depth0.shape[1:]),
            "student_latent": z0.new_zeros(t, s, z0.shape[1]),
        }
        for k, (cols, hist, depth, z_s) in enumerate(students):
            idx = self._tensor(pos[cols])
            out["history"][k, idx], out["depth"][k, idx] = hist, depth
            out["student_latent"][k, idx] = z_s
        ids = self._tensor(union.astype(np.int64))
        return {**out, "student_ids": ids, "hidden0": hidden0[ids].clone()}
