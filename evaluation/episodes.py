"""Run the protocol's episodes of one checkpoint, batched in the vectorised env.

The N env slots run protocol episodes one after another, each with its forward command
held for the whole episode (``Go1VecEnv.fix_commands``); a slot takes the next episode as
soon as it finishes one (``EpisodeRunner.run``). An episode ends when the robot falls
(an early termination), times out, or crosses its tile's goal line (a success: beyond it
lies the next level's tile).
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

from common.tasks import NUM_LEVELS, STUDENT, TEACHER, TERRAINS
from cts.config import RunConfig
from cts.modules.cts_policy import CTSPolicy
from cts.storage.checkpoint import (
    IncompatibleCheckpointError,
    check_compatible,
    load_checkpoint,
)
from evaluation.figures import expert_cosine_similarity
from evaluation.protocol import PROTOCOL_TERRAINS, EpisodeRecord, EpisodeSpec
from sim.env import Go1VecEnv
from sim.terrain_map import build_terrain_map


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

    @torch.no_grad()
    def run(
        self, specs: list[EpisodeSpec], progress: Callable[[int], None] | None = None
    ) -> EvaluationResult:
        """Every spec's episode; ``progress(n)`` is called as n more episodes finish.

        The N slots start on the first N specs; each slot's next spec is assigned ahead, so
        that a slot whose episode the env ends (a fall, a time limit) restarts on it at
        once, and a slot that crosses its goal line is ended (``end_episodes``) and
        restarts on it one step later."""
        env, p, n = self.env, self.policy, self.env.num_envs
        result = EvaluationResult()
        pending = list(reversed(specs))  # next spec to hand out: pending[-1]
        current: list[EpisodeSpec | None] = [None] * n
        following: list[EpisodeSpec | None] = [None] * n
        commands = np.zeros((n, 3), np.float32)

        def assign(slot: int, spec: EpisodeSpec) -> None:  # from the slot's next reset on
            env.assign(np.array([slot]), spec.terrain_id, spec.level, self.group)
            commands[slot] = (spec.vx, 0.0, 0.0)
            env.fix_commands(commands)

        for slot in range(n):
            spec = pending.pop() if pending else specs[-1]  # spare slots: never recorded
            current[slot] = spec if slot < len(specs) else None
            assign(slot, spec)
        obs = env.reset()
        for slot in range(n):
            if current[slot] is not None and pending:
                following[slot] = pending.pop()
                assign(slot, following[slot])
        students = np.arange(n) if self.student else np.arange(0)
        hidden = p.initial_hidden(students.size)
        lin_err, ang_err = np.zeros(n), np.zeros(n)
        samples = np.zeros(n, np.int64)
        restarting = np.zeros(n, bool)  # ended by us: its next step belongs to no spec
        while any(c is not None for c in current) or restarting.any():
            active = np.array([c is not None for c in current]) & ~restarting
            spec_of = [c if c is not None else specs[-1] for c in current]
            vx_cmd = np.array([c.vx for c in spec_of])
            finish = np.array([self.finish_x[c.terrain_id, c.level] for c in spec_of])
            a = p.act(obs, students, hidden)
            hidden = a.hidden
            mean, logits, experts = a.mean, a.logits, a.experts
            labels = [c.terrain for c in spec_of]
            self._accumulate(result, labels, active, torch.softmax(logits, -1), experts)
            res = env.step(mean.numpy())
            done = res.terminated | res.timed_out
            hidden[torch.as_tensor(done[students])] = 0.0
            # tracking error of the velocity reached this step, before any reset
            v, w = res.base_lin_vel, res.base_ang_vel
            lin_err[active] += np.hypot(v[active, 0] - vx_cmd[active], v[active, 1])
            ang_err[active] += np.abs(w[active, 2])
            samples[active] += 1
            ended = {o.slot: (o.terminated, o.success) for o in res.outcomes if active[o.slot]}
            crossed = active & ~done & (env.qpos[:, 0] >= finish)
            ended.update({int(i): (False, True) for i in np.flatnonzero(crossed)})
            for slot in np.flatnonzero(restarting & done):  # restarted on its current spec
                restarting[slot] = False
                if following[slot] is not None:
                    assign(slot, following[slot])
            for slot, (terminated, success) in ended.items():
                s, m = current[slot], samples[slot]
                result.records.append(EpisodeRecord(
                    terrain=s.terrain, level=s.level, vx=s.vx, terminated=terminated,
                    success=success, lin_vel_error=float(lin_err[slot] / m),
                    ang_vel_error=float(ang_err[slot] / m), length=int(m),
                ))  # fmt: skip
                if progress is not None:
                    progress(1)
                lin_err[slot] = ang_err[slot] = samples[slot] = 0
                current[slot], following[slot] = following[slot], None
                if current[slot] is None:
                    continue
                if not done[slot]:  # crossed its goal line: the env still runs it
                    env.end_episodes(np.array([slot]))
                    restarting[slot] = True
                if pending:  # assigned now if the env has restarted the slot, else then
                    following[slot] = pending.pop()
                    if done[slot]:
                        assign(slot, following[slot])
            obs = res.obs
        env.fix_commands(None)
        return result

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
