"""Run the protocol's episodes of one checkpoint, batched in the vectorised env.

Each wave assigns up to N protocol episodes to the N env slots, resets them with their
forward command held for the whole episode (``Go1VecEnv.fix_commands``) and steps until
every slot has finished its first episode; what a slot does after that is not recorded.
The deployable student path acts by default (depth, proprioceptive history, GRU), the
teacher path on request (privileged state; the unseen terrains, which have no task id of
their own, are given the flat task's). Actions are the policy's means, as deployed.

Besides one ``EpisodeRecord`` per episode, the run accumulates, per protocol terrain, the
router weights of every recorded step and the cosine similarity between the experts'
actions, for the paper's expert-usage and similarity figures.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from common.config import STUDENT, TEACHER, TRAIN_TASKS, RunConfig
from common.models.cts_policy import CTSPolicy
from evaluation.protocol import PROTOCOL_TERRAINS, EpisodeRecord, EpisodeSpec
from services.actor.sim.env import Go1VecEnv
from services.actor.sim.math_utils import quat_to_rot, to_body
from services.learner.checkpoint import check_compatible, load_checkpoint


@dataclass
class EvaluationResult:
    """Episode records and per-terrain router statistics of one checkpoint."""

    records: list[EpisodeRecord] = field(default_factory=list)
    usage_sum: dict[str, np.ndarray] = field(default_factory=dict)  # terrain -> [E]
    similarity_sum: dict[str, np.ndarray] = field(default_factory=dict)  # terrain -> [E, E]
    steps: dict[str, int] = field(default_factory=dict)  # terrain -> recorded steps

    def usage(self) -> tuple[list[str], np.ndarray]:
        """(terrains, [terrains, E] mean router weight per expert) in protocol order."""
        names = [t for t in PROTOCOL_TERRAINS if self.steps.get(t)]
        return names, np.stack([self.usage_sum[t] / self.steps[t] for t in names])

    def similarity(self) -> np.ndarray:
        """[E, E] mean cosine similarity between expert actions over every recorded step."""
        total = sum(self.steps.values())
        return sum(self.similarity_sum.values()) / max(total, 1)


def load_policy(path: Path, cfg: RunConfig) -> tuple[CTSPolicy, int]:
    """The policy of a training checkpoint (read without executing code) and its iteration.
    Raises ``IncompatibleCheckpointError`` naming what differs from ``cfg``."""
    state = load_checkpoint(path)
    check_compatible(cfg, state["config"])
    policy = CTSPolicy(cfg.policy, cfg.env)
    policy.load_state_dict(state["algorithm"]["policy"])
    policy.eval()
    return policy, int(state["iteration"])


def _cosine(experts: torch.Tensor) -> torch.Tensor:
    """experts [E, B, A] -> [B, E, E] cosine similarity between each pair's actions."""
    unit = experts / experts.norm(dim=-1, keepdim=True).clamp(min=1e-8)
    return torch.einsum("eba,fba->bef", unit, unit)


class EpisodeRunner:
    """Runs protocol episodes of one policy in a ``Go1VecEnv`` of ``num_envs`` slots."""

    def __init__(
        self, cfg: RunConfig, policy: CTSPolicy, num_envs: int, seed: int, student: bool = True
    ) -> None:
        self.cfg, self.policy, self.student = cfg, policy, student
        self.env = Go1VecEnv(cfg.env, seed=seed, num_envs=num_envs)
        self.group = STUDENT if student else TEACHER

    def run(
        self, specs: list[EpisodeSpec], progress: Callable[[int], None] | None = None
    ) -> EvaluationResult:
        """Every spec's episode; ``progress(n)`` is called as n more episodes finish."""
        result = EvaluationResult()
        n = self.env.num_envs
        for start in range(0, len(specs), n):
            self._wave(specs[start : start + n], result, progress)
        return result

    @torch.no_grad()
    def _wave(self, wave: list[EpisodeSpec], result: EvaluationResult, progress) -> None:
        env, p, k = self.env, self.policy, len(wave)
        ids = np.arange(env.num_envs)
        # slots beyond the wave repeat its last spec (simulated, never recorded)
        specs = wave + [wave[-1]] * (env.num_envs - k)
        env.assign(ids, np.array([s.terrain_id for s in specs]),
                   np.array([s.level for s in specs]), self.group)  # fmt: skip
        env.fix_commands(np.array([[s.vx, 0.0, 0.0] for s in specs], np.float32))
        obs = env.reset()
        hidden = p.initial_hidden(env.num_envs)
        active = np.arange(env.num_envs) < k
        lin_err, ang_err = np.zeros(env.num_envs), np.zeros(env.num_envs)
        samples = np.zeros(env.num_envs, np.int64)
        vx_cmd = np.array([s.vx for s in specs])
        labels = [s.terrain for s in specs]
        teacher_task = torch.as_tensor(np.where(obs.task_id < len(TRAIN_TASKS), obs.task_id, 0))
        while active.any():
            proprio = torch.as_tensor(obs.proprio)
            if self.student:
                z, hidden = p.student_latent(
                    torch.as_tensor(obs.proprio_history), torch.as_tensor(obs.depth),
                    proprio, hidden,
                )  # fmt: skip
            else:
                z = p.teacher_latent(
                    torch.as_tensor(obs.privileged), torch.as_tensor(obs.heightmap), teacher_task
                )
            mean, logits, experts = p.action_mean(z, proprio)
            self._accumulate(result, labels, active, torch.softmax(logits, -1), experts)
            res = env.step(mean.numpy())
            done = res.terminated | res.timed_out
            # the velocity the robot reached this step (finished slots are already reset)
            q, v = env.qpos, env.qvel
            body = to_body(quat_to_rot(q[:, 3:7]), v[:, 0:3])
            live = active & ~done
            lin_err[live] += np.hypot(body[live, 0] - vx_cmd[live], body[live, 1])
            ang_err[live] += np.abs(v[live, 5])
            samples[live] += 1
            for o in res.outcomes:
                if not active[o.slot]:
                    continue
                s, m = specs[o.slot], max(samples[o.slot], 1)
                result.records.append(EpisodeRecord(
                    terrain=s.terrain, level=s.level, vx=s.vx, terminated=o.terminated,
                    success=o.success, lin_vel_error=float(lin_err[o.slot] / m),
                    ang_vel_error=float(ang_err[o.slot] / m), length=o.length,
                ))  # fmt: skip
                active[o.slot] = False
                if progress is not None:
                    progress(1)
            hidden[torch.as_tensor(done)] = 0.0
            obs = res.obs
        env.fix_commands(None)

    @staticmethod
    def _accumulate(
        result: EvaluationResult,
        labels: list[str],
        active: np.ndarray,
        weights: torch.Tensor,
        experts: torch.Tensor,
    ) -> None:
        """Add this step's router weights [N, E] and expert cosines per terrain."""
        cos = _cosine(experts)
        for terrain in set(labels):
            sel = torch.as_tensor(active & (np.array(labels) == terrain))
            if not bool(sel.any()):
                continue
            e = weights.shape[1]
            result.usage_sum.setdefault(terrain, np.zeros(e))
            result.similarity_sum.setdefault(terrain, np.zeros((e, e)))
            result.usage_sum[terrain] += weights[sel].sum(0).numpy()
            result.similarity_sum[terrain] += cos[sel].sum(0).numpy()
            result.steps[terrain] = result.steps.get(terrain, 0) + int(sel.sum())
