"""Run the protocol's episodes of one checkpoint, batched in the vectorised env.

Each wave assigns up to N protocol episodes to the N env slots, resets them with their
forward command held for the whole episode (``Go1VecEnv.fix_commands``) and steps until
every slot has finished its first episode; what a slot does after that is not recorded.
An episode ends when the robot falls (an early termination), times out, or crosses its
tile's goal line (a success: beyond it lies the next level's tile).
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

from common.config import NUM_LEVELS, STUDENT, TEACHER, TERRAINS, TRAIN_TASKS, RunConfig
from common.models.cts_policy import CTSPolicy
from evaluation.figures import expert_cosine_similarity
from evaluation.protocol import PROTOCOL_TERRAINS, EpisodeRecord, EpisodeSpec
from services.actor.sim.env import Go1VecEnv
from services.actor.sim.terrain import build_terrain_map
from services.learner.checkpoint import (
    IncompatibleCheckpointError,
    check_compatible,
    load_checkpoint,
)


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
    try:
        policy.load_state_dict(state["algorithm"]["policy"])
    except (KeyError, RuntimeError) as err:  # saved by other code: names or shapes differ
        msg = f"{path}: the policy's weights do not fit: {err}"
        raise IncompatibleCheckpointError(msg) from None
    policy.eval()
    return policy, int(state["iteration"])


class EpisodeRunner:
    """Runs protocol episodes of one policy in a ``Go1VecEnv`` of ``num_envs`` slots."""

    def __init__(
        self,
        cfg: RunConfig,
        policy: CTSPolicy,
        num_envs: int,
        seed: int,
        student: bool = True,
        terrain_seed: int | None = None,
    ) -> None:
        """``seed``: the env's random stream; ``terrain_seed`` (default ``seed``): the
        terrain map's, the same for every part of a run split over processes."""
        self.cfg, self.policy, self.student = cfg, policy, student
        terrain = build_terrain_map(cfg.env.terrain, seed if terrain_seed is None else terrain_seed)
        self.env = Go1VecEnv(cfg.env, seed=seed, num_envs=num_envs, terrain=terrain)
        self.group = STUDENT if student else TEACHER
        # an episode ends at its tile's goal line: further on lies the next level's tile
        self.finish_x = np.array(
            [[terrain.waypoints(t, lv)[-1, 0] for lv in range(NUM_LEVELS)]
             for t in range(len(TERRAINS))]
        )  # fmt: skip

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
        finish = np.array([self.finish_x[s.terrain_id, s.level] for s in specs])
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
            # tracking error of the velocity reached this step, before any reset
            v, w = res.base_lin_vel, res.base_ang_vel
            lin_err[active] += np.hypot(v[active, 0] - vx_cmd[active], v[active, 1])
            ang_err[active] += np.abs(w[active, 2])
            samples[active] += 1
            ended = {o.slot: (o.terminated, o.success) for o in res.outcomes if active[o.slot]}
            crossed = active & ~res.terminated & ~res.timed_out & (env.qpos[:, 0] >= finish)
            ended.update({int(i): (False, True) for i in np.flatnonzero(crossed)})
            for slot, (terminated, success) in ended.items():
                s, m = specs[slot], samples[slot]
                result.records.append(EpisodeRecord(
                    terrain=s.terrain, level=s.level, vx=s.vx, terminated=terminated,
                    success=success, lin_vel_error=float(lin_err[slot] / m),
                    ang_vel_error=float(ang_err[slot] / m), length=int(m),
                ))  # fmt: skip
                active[slot] = False
                if progress is not None:
                    progress(1)
            hidden[torch.as_tensor(res.terminated | res.timed_out)] = 0.0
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
        """Add this step's router weights [N, E] and the cosine similarity between the
        expert actions [E, N, 12] of the recorded envs, per terrain."""
        actions = experts.permute(1, 0, 2).numpy()  # [N, E, 12]
        names = np.array(labels)
        for terrain in set(labels):
            sel = active & (names == terrain)
            count = int(sel.sum())
            if not count:
                continue
            e = weights.shape[1]
            result.usage_sum.setdefault(terrain, np.zeros(e))
            result.similarity_sum.setdefault(terrain, np.zeros((e, e)))
            result.usage_sum[terrain] += weights.numpy()[sel].sum(0)
            result.similarity_sum[terrain] += count * expert_cosine_similarity(actions[sel])
            result.steps[terrain] = result.steps.get(terrain, 0) + count
