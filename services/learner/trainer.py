"""In-process trainer: the batched Go1 env and the CTS-MoE update in one process.

Each iteration collects T policy steps of all N envs (teacher envs act through the teacher
encoder, student envs through the student encoder and its GRU), runs ``CTSPPO.update`` on
the batch, logs progress to stdout and TensorBoard, and checkpoints every
``save_interval`` iterations. Env assignments (task, level, group) are fixed at start:
tasks cycle over ``trainer.tasks``, levels are drawn from 0..``max_initial_level`` and the
first ``student_fraction`` of the envs form the student group.

Resuming restores the learner exactly (weights, optimisers, POPArt, normalisers, learning
rate, torch RNG) and continues the iteration count; the envs start new episodes.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch.utils.tensorboard import SummaryWriter

from common.config import STUDENT, TEACHER, TRAIN_TASKS, RunConfig
from common.models.cts_policy import CTSPolicy
from services.actor.sim.env import Go1VecEnv
from services.actor.sim.observations import Observations
from services.learner.checkpoint import latest_checkpoint, load_checkpoint, save_checkpoint
from services.learner.cts_ppo import CTSPPO, UpdateStats
from services.learner.rollout import RolloutBatch


class IncompatibleCheckpointError(ValueError):
    """A checkpoint was written for networks or observations of another shape."""


@dataclass
class RolloutInfo:
    """What the envs did during one rollout."""

    seconds: float = 0.0
    reward_per_task: dict[str, float] = field(default_factory=dict)  # mean per step
    episode_lengths: list[int] = field(default_factory=list)
    episode_returns: list[float] = field(default_factory=list)
    successes: int = 0


def fixed_assignments(cfg: RunConfig, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    """(task [N], level [N], group [N]) for the in-process trainer."""
    n = cfg.env.num_envs
    ids = np.array([TRAIN_TASKS.index(t) for t in cfg.trainer.tasks])
    task = ids[np.arange(n) % len(ids)]
    level = rng.integers(0, cfg.trainer.max_initial_level + 1, n)
    group = np.full(n, TEACHER, np.int8)
    group[: round(cfg.student_fraction * n)] = STUDENT
    return task, level, group


def check_compatible(cfg: RunConfig, saved: dict) -> None:
    """Raise ``IncompatibleCheckpointError`` naming every network or observation setting that
    differs between ``cfg`` and a checkpoint's saved config."""
    old = RunConfig.model_validate(saved)
    diffs = [
        f"policy.{k}: checkpoint {v!r}, config {getattr(cfg.policy, k)!r}"
        for k, v in old.policy.model_dump().items()
        if getattr(cfg.policy, k) != v and k not in ("init_std",)
    ]
    ob_old, ob_new = old.env.observations, cfg.env.observations
    if ob_old.history_length != ob_new.history_length:
        diffs.append(
            f"env.observations.history_length: checkpoint {ob_old.history_length}, "
            f"config {ob_new.history_length}"
        )
    old_hw, new_hw = (
        (ob_old.depth.height, ob_old.depth.width),
        (ob_new.depth.height, ob_new.depth.width),
    )
    if old_hw != new_hw:
        diffs.append(
            f"env.observations.depth (height, width): checkpoint {old_hw}, config {new_hw}"
        )
    if diffs:
        raise IncompatibleCheckpointError(
            "checkpoint does not fit this config:\n  " + "\n  ".join(diffs)
        )


class Trainer:
    def __init__(self, cfg: RunConfig, run_dir: Path, resume: bool = True) -> None:
        self.cfg = cfg
        self.run_dir = Path(run_dir)
        if cfg.trainer.torch_threads:
            torch.set_num_threads(cfg.trainer.torch_threads)
        torch.manual_seed(cfg.seed)
        self.device = torch.device(cfg.trainer.device)
        self.alg = CTSPPO(cfg, self.device)
        self.env = Go1VecEnv(cfg.env, seed=cfg.seed)
        self.env.assign(np.arange(self.env.num_envs), *fixed_assignments(cfg, self.env.rng))
        self.obs = self.env.reset()
        self.hidden = self.alg.policy.initial_hidden(self.env.num_envs, self.device)
        self.iteration = 0
        self.ckpt_dir = self.run_dir / "checkpoints"
        if resume and (path := latest_checkpoint(self.ckpt_dir)) is not None:
            self.load(path)
        self.writer = SummaryWriter(self.run_dir / "tensorboard")

    @property
    def policy(self) -> CTSPolicy:
        return self.alg.policy

    # ------------------------------------------------------------------ rollout
    def _tensor(self, a: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(a, device=self.device)

    @torch.no_grad()
    def collect(self) -> tuple[RolloutBatch, RolloutInfo]:
        """T policy steps of every env with the current policy."""
        t0 = time.perf_counter()
        steps, p = self.cfg.trainer.steps_per_env, self.policy
        sid = torch.as_tensor(np.flatnonzero(self.obs.group == STUDENT), device=self.device)
        rows: dict[str, list[torch.Tensor]] = {}

        def keep(**named: torch.Tensor) -> None:
            for k, v in named.items():
                rows.setdefault(k, []).append(v)

        hidden0 = self.hidden[sid].clone()
        info = RolloutInfo()
        reward_sum = np.zeros(len(TRAIN_TASKS))
        reward_n = np.zeros(len(TRAIN_TASKS))
        for _ in range(steps):
            o = self._obs_tensors(self.obs)
            keep(proprio=o["proprio"], privileged=o["privileged"], heightmap=o["heightmap"])
            keep(task=o["task"], student=o["group"] == STUDENT)
            z = p.teacher_latent(o["privileged"], o["heightmap"], o["task"])
            hist, depth = o["proprio_history"][sid], o["depth"][sid]
            z_s, h = p.student_latent(hist, depth, o["proprio"][sid], self.hidden[sid])
            z[sid] = z_s
            self.hidden[sid] = h
            keep(history=hist, depth=depth, student_latent=z_s)
            mean, _, _ = p.action_mean(z, o["proprio"])
            p.distribution.update(mean)
            actions = p.distribution.sample()
            keep(actions=actions, log_prob=p.distribution.log_prob(actions))
            keep(action_mean=mean, action_std=p.distribution.std)
            res = self.env.step(actions.cpu().numpy())
            done = res.terminated | res.timed_out
            keep(rewards=self._tensor(res.reward), dones=self._tensor(done))
            keep(timeouts=self._tensor(res.timed_out))
            self.hidden[self._tensor(done)] = 0.0
            np.add.at(reward_sum, self.obs.task_id, res.reward)
            np.add.at(reward_n, self.obs.task_id, 1)
            for out in res.outcomes:
                info.episode_lengths.append(out.length)
                info.episode_returns.append(sum(out.returns.values()))
                info.successes += int(out.success)
            self.obs = res.obs
        o = self._obs_tensors(self.obs)
        for k in ("proprio", "privileged", "heightmap", "task"):
            rows[k].append(o[k])
        batch = RolloutBatch(
            **{k: torch.stack(v) for k, v in rows.items()}, student_ids=sid, hidden0=hidden0
        )
        info.reward_per_task = {
            TRAIN_TASKS[k]: float(reward_sum[k] / reward_n[k])
            for k in range(len(TRAIN_TASKS))
            if reward_n[k]
        }
        info.seconds = time.perf_counter() - t0
        return batch, info

    def _obs_tensors(self, obs: Observations) -> dict[str, torch.Tensor]:
        return {
            "proprio": self._tensor(obs.proprio),
            "proprio_history": self._tensor(obs.proprio_history),
            "depth": self._tensor(obs.depth),
            "heightmap": self._tensor(obs.heightmap),
            "privileged": self._tensor(obs.privileged),
            "task": self._tensor(obs.task_id),
            "group": self._tensor(obs.group),
        }

    # ------------------------------------------------------------------ loop
    def train(self, iterations: int) -> list[tuple[RolloutInfo, UpdateStats]]:
        """Run ``iterations`` more iterations; returns each one's rollout and update stats."""
        history = []
        end = self.iteration + iterations
        while self.iteration < end:
            batch, info = self.collect()
            t0 = time.perf_counter()
            stats = self.alg.update(batch)
            update_s = time.perf_counter() - t0
            self.iteration += 1
            self.log(info, stats, update_s, batch.num_steps * batch.num_envs)
            if self.iteration % self.cfg.trainer.save_interval == 0 or self.iteration == end:
                self.save()
            history.append((info, stats))
        self.writer.flush()
        return history

    def log(self, info: RolloutInfo, s: UpdateStats, update_s: float, samples: int) -> None:
        """One progress block on stdout and the same figures as TensorBoard scalars."""
        it, w = self.iteration, self.writer
        rate = samples / (info.seconds + update_s)
        ep_len = float(np.mean(info.episode_lengths)) if info.episode_lengths else 0.0
        episodes = f"episodes {len(info.episode_lengths)}"
        if info.episode_lengths:
            episodes += f", mean length {ep_len:.0f}, successes {info.successes}"
        rewards = "  ".join(f"{k} {v:+.3f}" for k, v in info.reward_per_task.items())
        usage = "  ".join(
            f"{task} " + "/".join(f"{100 * u:.0f}" for u in s.expert_usage_per_task[k])
            for k, task in enumerate(TRAIN_TASKS)
            if task in info.reward_per_task
        )
        print(
            f"it {it:5d} | {rate:7.0f} env-steps/s (collect {info.seconds:.2f} s, update "
            f"{update_s:.2f} s) | {episodes}\n"
            f"   reward/step  {rewards}\n"
            f"   value {s.value_loss:.4f}  surrogate t {s.surrogate_teacher:+.4f} "
            f"s {s.surrogate_student:+.4f}  entropy {s.entropy:.3f}  distill "
            f"{s.distill_loss:.4f}  kl {s.kl:.4f}  lr {s.learning_rate:.2e}  router entropy "
            f"{s.router_entropy:.3f}  skipped {s.skipped_steps}\n"
            f"   expert usage % {usage}",
            flush=True,
        )
        for k, v in info.reward_per_task.items():
            w.add_scalar(f"Train/mean_reward/{k}", v, it)
        if info.episode_lengths:
            w.add_scalar("Train/mean_episode_length", ep_len, it)
            w.add_scalar("Train/mean_episode_return", float(np.mean(info.episode_returns)), it)
        for name in (
            "value_loss", "surrogate_teacher", "surrogate_student", "entropy", "distill_loss",
            "router_entropy", "balance_loss", "logit_loss",
        ):  # fmt: skip
            w.add_scalar(f"Loss/{name}", getattr(s, name), it)
        w.add_scalar("Policy/kl", s.kl, it)
        w.add_scalar("Policy/learning_rate", s.learning_rate, it)
        w.add_scalar(
            "Policy/mean_std", float(self.policy.distribution.std_param.detach().mean()), it
        )
        w.add_scalar("Perf/env_steps_per_s", rate, it)
        w.add_scalar("Perf/skipped_steps", s.skipped_steps, it)
        for k, task in enumerate(TRAIN_TASKS):
            w.add_scalar(f"Value/loss/{task}", s.value_loss_per_task[k], it)
            for e, u in enumerate(s.expert_usage_per_task[k]):
                w.add_scalar(f"Router/usage/{task}/expert_{e}", u, it)

    # ------------------------------------------------------------------ checkpoints
    def state(self) -> dict:
        return {
            "iteration": self.iteration,
            "config": self.cfg.model_dump(mode="json"),
            "algorithm": self.alg.state_dict(),
            "rng": {
                "torch": torch.get_rng_state(),
                "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
            },
        }

    def save(self) -> Path:
        return save_checkpoint(
            self.ckpt_dir, self.iteration, self.state(), self.cfg.trainer.keep_checkpoints
        )

    def load(self, path: Path) -> None:
        """Restore the learner from a checkpoint (refusing one of other network shapes)."""
        state = load_checkpoint(path, self.device)
        check_compatible(self.cfg, state["config"])
        self.alg.load_state_dict(state["algorithm"])
        torch.set_rng_state(state["rng"]["torch"].cpu())
        if state["rng"].get("cuda") and torch.cuda.is_available():
            torch.cuda.set_rng_state_all([r.cpu() for r in state["rng"]["cuda"]])
        self.iteration = int(state["iteration"])
        print(f"resumed from {path} at iteration {self.iteration}", flush=True)
