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
from pathlib import Path

import numpy as np
import torch
from torch.utils.tensorboard import SummaryWriter

from common.config import TRAIN_TASKS, RunConfig
from common.models.cts_policy import CTSPolicy
from common.rollout import RolloutBatch
from services.actor.assignments import fixed_assignments
from services.actor.collector import RolloutCollector, RolloutInfo
from services.actor.sim.env import Go1VecEnv
from services.learner.checkpoint import (
    learner_state,
    restore_newest,
    save_checkpoint,
)
from services.learner.cts_ppo import CTSPPO, UpdateStats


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
        steps = cfg.trainer.steps_per_env
        self.collector = RolloutCollector(self.env, self.alg.policy, steps, self.device)
        self.iteration = 0
        self.ckpt_dir = self.run_dir / "checkpoints"
        if resume and (restored := restore_newest(self.alg, cfg, self.ckpt_dir)) is not None:
            self._resumed(*restored)
        self.writer = SummaryWriter(self.run_dir / "tensorboard")

    @property
    def policy(self) -> CTSPolicy:
        return self.alg.policy

    def collect(self) -> tuple[RolloutBatch, RolloutInfo]:
        """T policy steps of every env with the current policy."""
        return self.collector.collect()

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
    def save(self) -> Path:
        state = learner_state(self.cfg, self.iteration, self.alg)
        return save_checkpoint(
            self.ckpt_dir, self.iteration, state, self.cfg.trainer.keep_checkpoints
        )

    def _resumed(self, iteration: int, path: Path) -> None:
        self.iteration = iteration
        # new episodes from a new random stream, not a replay of the first iterations'
        self.env.rng = np.random.default_rng([self.cfg.seed, self.iteration])
        print(f"resumed from {path} at iteration {self.iteration}", flush=True)
