"""In-process training: the batched Go1 env and the CTS-MoE update in one process.

    python -m cts.runners.inprocess --config FILE [--iterations N] [--run-dir DIR] [--fresh]

writes checkpoints and TensorBoard scalars under ``<trainer.log_dir>/<name>/`` (or
``--run-dir``) and resumes from the newest checkpoint there unless ``--fresh`` is given.

Each iteration collects T policy steps of all N envs (teacher envs act through the teacher
encoder, student envs through the student encoder and its GRU), runs ``CTSPPO.update`` on
the batch, logs progress to stdout and TensorBoard, and checkpoints every
``save_interval`` iterations.

The curriculum runs in process through the cluster's own code: the envs are the N slots of
a ``CurriculumState`` (its task and student layout, its initial levels); as an episode
ends, before the env resets, ``curriculum_step.advance_levels`` draws its next level by the
paper's rule, as an actor does, and ``CurriculumState.apply`` records it, as the curriculum
service does, so a new level takes effect from the very next episode. The state is saved
beside the checkpoints (``cluster.curriculum_state``) and restored on resume.

Resuming restores the learner exactly (weights, optimisers, POPArt, normalisers, learning
rate, torch RNG) and the levels, and continues the iteration count; the envs start new
episodes.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.utils.tensorboard import SummaryWriter

from common.atomic_file import WriteError
from common.messages import Outcomes
from common.tasks import TRAIN_TASKS
from cts.algorithms.cts_ppo import CTSPPO, BadBatchError, UpdateStats
from cts.config import RunConfig, load_config, make_config
from cts.curriculum_state import CurriculumState, StateError
from cts.modules.cts_policy import CTSPolicy
from cts.runners.collector import RolloutCollector, RolloutInfo
from cts.runners.report import (
    iteration_scalars,
    level_scalars,
    reward_per_task,
    write_tensorboard,
)
from cts.storage.checkpoint import (
    NonFiniteStateError,
    learner_state,
    restore_newest,
    save_checkpoint,
)
from cts.storage.rollout import RolloutBatch
from sim.curriculum_step import advance_levels
from sim.env import EpisodeOutcome, Go1VecEnv

TRAINER = "trainer"  # the in-process curriculum's one lease holder
TRAINER_SESSION = "0" * 16  # the trainer is its own only actor


@dataclass
class Iteration:
    """What one iteration did."""

    info: RolloutInfo
    stats: UpdateStats
    reward_per_task: dict[str, float]  # mean reward per env-step of each task in its batch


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
        self.iteration = 0
        self.ckpt_dir = self.run_dir / "checkpoints"
        self.curriculum_path = self.run_dir / cfg.cluster.curriculum_state
        self.curriculum = CurriculumState(cfg)
        restored = restore_newest(self.alg, cfg, self.ckpt_dir) if resume else None
        if restored is not None and self.curriculum_path.is_file():
            try:
                self.curriculum = CurriculumState.load(self.curriculum_path, cfg)
            except StateError as err:
                print(f"curriculum state not restored ({err}): levels start anew", flush=True)
        self.curriculum_rng = np.random.default_rng([cfg.seed, 1])
        leased = self.curriculum.lease(TRAINER, self.env.num_envs)
        self.slot_of_env = np.array([a.slot for a in leased])  # env i runs this slot
        self._env_of_slot = {int(s): i for i, s in enumerate(self.slot_of_env)}
        self._assign(leased)
        self.env.on_episode_end = self._episodes_ended
        steps = cfg.trainer.steps_per_env
        self.collector = RolloutCollector(self.env, self.alg.policy, steps, self.device)
        if restored is not None:
            self._resumed(*restored)
        self.writer = SummaryWriter(self.run_dir / "tensorboard")

    # ------------------------------------------------------------------ curriculum
    def _assign(self, slots) -> None:
        """Each slot's env runs the slot's assignment from its next episode on."""
        for a in slots:
            self.env.assign(np.array([self._env_of_slot[a.slot]]), a.task, a.level, a.group)

    def _episodes_ended(self, outcomes: list[EpisodeOutcome]) -> None:
        """The curriculum rule on finished episodes, before their envs reset."""
        records = advance_levels(self.env, outcomes, self.slot_of_env, self.curriculum_rng)
        if records:
            msg = Outcomes(actor=TRAINER, session=TRAINER_SESSION, outcomes=records)
            self.curriculum.apply(msg)

    def mean_levels(self) -> dict[str, float]:
        """Mean curriculum level per training task."""
        return self.curriculum.summary().mean_level

    @property
    def policy(self) -> CTSPolicy:
        return self.alg.policy

    def collect(self) -> tuple[RolloutBatch, RolloutInfo]:
        """T policy steps of every env with the current policy."""
        return self.collector.collect()

    # ------------------------------------------------------------------ loop
    def train(self, iterations: int, save_at_end: bool = True) -> list[Iteration]:
        """Run ``iterations`` more iterations, checkpointing every ``save_interval`` and (with
        ``save_at_end``) after the last; returns what each one did."""
        history = []
        end = self.iteration + iterations
        while self.iteration < end:
            batch, info = self.collect()
            t0 = time.perf_counter()
            try:
                stats = self.alg.update(batch)
            except BadBatchError as err:  # undone: collect again on the same weights
                print(f"skipped a batch: {err}", flush=True)
                continue
            update_s = time.perf_counter() - t0
            self.iteration += 1
            done = Iteration(info, stats, reward_per_task(batch))
            self.log(done, update_s, batch.num_steps * batch.num_envs)
            at_end = save_at_end and self.iteration == end
            if self.iteration % self.cfg.trainer.save_interval == 0 or at_end:
                self.save()
            history.append(done)
        self.writer.flush()
        return history

    def log(self, done: Iteration, update_s: float, samples: int) -> None:
        """One progress block on stdout and the iteration's report as TensorBoard scalars
        (the same figures the learner service exports to Prometheus)."""
        it, info, s, rewards = self.iteration, done.info, done.stats, done.reward_per_task
        rate = samples / (info.seconds + update_s)
        levels = self.mean_levels()
        std = float(self.policy.distribution.std_param.detach().mean())
        scalars = iteration_scalars(s, rewards, info.summaries(), std, update_s, rate)
        write_tensorboard(self.writer, scalars + level_scalars(levels), it)
        episodes = f"episodes {len(info.episode_lengths)}"
        if info.episode_lengths:
            mean_length = float(np.mean(info.episode_lengths))
            episodes += f", mean length {mean_length:.0f}, successes {info.successes}"
        usage = "  ".join(
            f"{task} " + "/".join(f"{100 * u:.0f}" for u in s.expert_usage_per_task[k])
            for k, task in enumerate(TRAIN_TASKS)
            if task in rewards
        )
        print(
            f"it {it:5d} | {rate:7.0f} env-steps/s (collect {info.seconds:.2f} s, update "
            f"{update_s:.2f} s) | {episodes}\n"
            f"   reward/step  " + "  ".join(f"{k} {v:+.3f}" for k, v in rewards.items()) + "\n"
            f"   value {s.value_loss:.4f}  surrogate t {s.surrogate_teacher:+.4f} "
            f"s {s.surrogate_student:+.4f}  entropy {s.entropy:.3f}  distill "
            f"{s.distill_loss:.4f}  kl {s.kl:.4f}  lr {s.learning_rate:.2e}  router entropy "
            f"{s.router_entropy:.3f}  skipped {s.skipped_steps}\n"
            f"   expert usage % {usage}\n"
            f"   level  " + "  ".join(f"{k} {v:.1f}" for k, v in levels.items()),
            flush=True,
        )

    # ------------------------------------------------------------------ checkpoints
    def save(self) -> Path | None:
        """The curriculum state and a checkpoint; a failed write (a full disk) is reported
        and training goes on, the earlier files kept. None if the checkpoint failed."""
        try:
            self.curriculum.save(self.curriculum_path)
            state = learner_state(self.cfg, self.iteration, self.alg)
            return save_checkpoint(
                self.ckpt_dir, self.iteration, state, self.cfg.trainer.keep_checkpoints
            )
        except (WriteError, NonFiniteStateError) as err:
            print(f"not saved at iteration {self.iteration}: {err}", flush=True)
            return None

    def _resumed(self, iteration: int, path: Path) -> None:
        self.iteration = iteration
        # new episodes from a new random stream, not a replay of the first iterations'
        self.env.rng = np.random.default_rng([self.cfg.seed, self.iteration])
        print(f"resumed from {path} at iteration {self.iteration}", flush=True)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="Train CTS-MoE in one process.")
    parser.add_argument("--config", type=Path, help="YAML overrides (default: the paper's run)")
    parser.add_argument("--iterations", type=int, help="iterations to run (default: config)")
    parser.add_argument("--run-dir", type=Path, help="default: <trainer.log_dir>/<name>")
    parser.add_argument("--fresh", action="store_true", help="ignore existing checkpoints")
    args = parser.parse_args(argv)
    cfg = load_config(args.config) if args.config else make_config()
    run_dir = args.run_dir or Path(cfg.trainer.log_dir) / cfg.name
    trainer = Trainer(cfg, run_dir, resume=not args.fresh)
    total = cfg.trainer.iterations if args.iterations is None else args.iterations
    print(
        f"training {cfg.name}: {cfg.env.num_envs} envs x {cfg.trainer.steps_per_env} steps per "
        f"iteration on {cfg.trainer.device}, writing to {run_dir}",
        flush=True,
    )
    trainer.train(max(total - trainer.iteration, 0) if args.iterations is None else total)


if __name__ == "__main__":
    main()
