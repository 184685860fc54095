"""In-process trainer on the real env: learning trend, exact resume, safe checkpoints."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest
import torch
from batches import random_batch, small_config

from common.tasks import STUDENT, TRAIN_TASKS
from cts.config import RunConfig
from cts.curriculum_state import CurriculumState
from cts.runners.inprocess import Trainer
from cts.runners.inprocess import main as train_main
from cts.runners.report import reward_per_task
from cts.storage.checkpoint import (
    CheckpointError,
    IncompatibleCheckpointError,
    list_checkpoints,
    load_checkpoint,
)


def tiny_run(**over: dict) -> RunConfig:
    base = {
        "env": {"num_envs": 8},
        "trainer": {"steps_per_env": 12, "save_interval": 2, "keep_checkpoints": 2},
    }
    for k, v in over.items():
        base[k] = {**base.get(k, {}), **v}
    return small_config(**base)


def test_collect_builds_a_valid_batch_with_the_student_columns(tmp_path: Path) -> None:
    cfg = tiny_run(env={"num_envs": 8})
    tr = Trainer(cfg, tmp_path, resume=False)
    batch, _ = tr.collect()
    batch.validate(cfg)
    assert batch.proprio.shape == (13, 8, 45) and batch.actions.shape == (12, 8, 12)
    students = np.flatnonzero(tr.collector.obs.group == STUDENT)
    layout = [s.slot for s in CurriculumState(cfg).lease("x", 8) if s.group == STUDENT]
    assert batch.student_ids.tolist() == students.tolist() == layout  # the curriculum's
    assert len(layout) == 1  # 15 % of 8 envs
    (k,) = layout
    assert batch.student[:, k].all() and batch.student.sum() == batch.student[:, k].sum()
    assert batch.depth.abs().sum() > 0  # the student's camera sees the floor
    assert set(reward_per_task(batch)) == set(TRAIN_TASKS[: cfg.env.num_envs])  # env j: task j


def flat_rewards(seed: int, run_dir: Path, learn: bool, iterations: int = 30) -> np.ndarray:
    """Mean reward per step on flat ground for each of ``iterations`` rollouts: with the
    CTS-MoE update after each one (``learn``), or of the initial policy, never updated."""
    # 2 s episodes: every rollout mixes episode phases, so the control's reward holds steady
    # instead of following one episode from the spawn; a fixed learning rate: over the first
    # few thousand samples the KL-adaptive rate of these tiny networks sits near its floor;
    # the unclipped reward (the margins below were measured on it; the clip is tested with
    # the rewards)
    cfg = tiny_run(
        env={
            "num_envs": 16,
            "sim": {"episode_length_s": 2.0},
            "rewards": {"only_positive_rewards": False},
        },
        trainer={"tasks": ["flat"], "steps_per_env": 24, "save_interval": 1000},
        algorithm={"schedule": "fixed"},
    ).model_copy(update={"seed": seed})
    tr = Trainer(cfg, run_dir, resume=False)
    if learn:
        return np.array([it.reward_per_task["flat"] for it in tr.train(iterations)])
    return np.array([reward_per_task(tr.collect()[0])["flat"] for _ in range(iterations)])


def test_training_on_flat_beats_the_same_policy_left_untrained(tmp_path: Path) -> None:
    # Learning against a no-learning control from the same seed (same initial policy, same
    # envs), over five seeds: what the update adds, whatever the physics engine's exact
    # trajectories. Per seed, the last 10 of 30 iterations of each run are compared.
    gains = []
    for seed in range(5):
        learned = flat_rewards(seed, tmp_path / f"learn{seed}", learn=True)
        control = flat_rewards(seed, tmp_path / f"control{seed}", learn=False)
        gains.append(learned[-10:].mean() - control[-10:].mean())
    # measured gains per step (MuJoCo 4.1): 0.0036-0.0061 on four seeds, -0.0011 on one
    # (median 0.0040); with a seventh training task (one more critic head and task input, so
    # other initial weights) 0.0017-0.0037 on three, -0.0087 and -0.0007 on two (median
    # 0.0017). A seed can lose: the unclipped reward per step is negative this early, and a
    # fall's penalty (-5 on flat) is smaller than what a longer episode adds up to, so a
    # policy that ends its episodes sooner earns a better return and a worse reward per
    # step. The control's 10-iteration means wander by about 0.001. With the update broken
    # on purpose (advantages negated, or zeroed) the gains were -0.010 to -0.035 on every
    # seed measured, so the median sits below zero.
    assert np.median(gains) > 0.0005, gains


def test_resume_gives_the_same_next_update_as_an_uninterrupted_run(tmp_path: Path) -> None:
    cfg = tiny_run()
    a = Trainer(cfg, tmp_path, resume=False)
    for seed in (1, 2):  # some history: Adam moments, POPArt statistics, normalisers
        a.alg.update(random_batch(cfg, t=6, n=8, s=1, seed=seed))
    a.iteration = 2
    a.save()
    nxt = random_batch(cfg, t=6, n=8, s=1, seed=3)
    a.alg.update(nxt)
    b = Trainer(cfg, tmp_path, resume=True)
    assert b.iteration == 2
    b.alg.update(nxt)
    for name in ("policy", "critic"):
        sa, sb = getattr(a.alg, name).state_dict(), getattr(b.alg, name).state_dict()
        for k in sa:
            assert torch.equal(sa[k], sb[k]), f"{name}.{k} differs after resume"
    assert a.alg.learning_rate == b.alg.learning_rate


def test_trainer_checkpoints_keep_the_last_k_and_continue_the_count(tmp_path: Path) -> None:
    cfg = tiny_run()
    Trainer(cfg, tmp_path, resume=False).train(5)
    names = [p.name for p in list_checkpoints(tmp_path / "checkpoints")]
    assert names == ["model_000004.pt", "model_000005.pt"]  # every 2, the end, keep 2
    resumed = Trainer(cfg, tmp_path, resume=True)
    assert resumed.iteration == 5
    resumed.train(1)
    assert list_checkpoints(tmp_path / "checkpoints")[-1].name == "model_000006.pt"
    resumed.train(1, save_at_end=False)  # iteration 7: neither the interval nor the end
    assert list_checkpoints(tmp_path / "checkpoints")[-1].name == "model_000006.pt"
    resumed.train(1, save_at_end=False)  # iteration 8: the interval's checkpoint still
    assert list_checkpoints(tmp_path / "checkpoints")[-1].name == "model_000008.pt"
    assert not list((tmp_path / "checkpoints").glob("*.tmp"))
    assert list((tmp_path / "tensorboard").glob("events.out.tfevents.*"))


def test_checkpoint_of_other_network_sizes_is_refused(tmp_path: Path) -> None:
    Trainer(tiny_run(), tmp_path, resume=False).save()
    other = tiny_run(policy={"num_experts": 3, "gru_hidden": 8})
    with pytest.raises(IncompatibleCheckpointError) as err:
        Trainer(other, tmp_path, resume=True)
    assert "policy.num_experts: checkpoint 6, config 3" in str(err.value)
    assert "policy.gru_hidden: checkpoint 16, config 8" in str(err.value)


class Boom:
    def __reduce__(self):  # runs on unpickling
        return (print, ("code ran",))


@pytest.mark.filterwarnings("ignore:Detected pickle protocol")
def test_checkpoints_load_without_executing_code(tmp_path: Path, capsys) -> None:
    path = tmp_path / "model_000001.pt"
    torch.save({"iteration": 1, "config": {}, "algorithm": Boom(), "rng": {}}, path)
    with pytest.raises(CheckpointError, match="cannot be read safely"):
        load_checkpoint(path)
    assert "code ran" not in capsys.readouterr().out
    path.write_bytes(pickle.dumps({"iteration": 1}))
    with pytest.raises(CheckpointError):
        load_checkpoint(path)
    torch.save({"iteration": 1}, path)
    with pytest.raises(CheckpointError, match="missing"):
        load_checkpoint(path)


def test_train_command_runs_and_resumes(tmp_path: Path, capsys) -> None:
    cfg_file = tmp_path / "run.yaml"
    cfg_file.write_text(
        "env:\n  num_envs: 4\ntrainer:\n  steps_per_env: 4\n  tasks: [flat]\n"
        "policy:\n  gru_hidden: 8\n  expert_hidden: [16]\n  router_hidden: [16]\n"
        "  critic_hidden: [16]\n  privileged_hidden: [16]\n  heightmap_hidden: [16]\n"
        "  history_hidden: [16]\n  depth_channels: [2, 2, 2]\n"
    )
    run = tmp_path / "run"
    train_main(["--config", str(cfg_file), "--iterations", "2", "--run-dir", str(run)])
    out = capsys.readouterr().out
    assert "it     1 |" in out and "it     2 |" in out and "reward/step  flat" in out
    train_main(["--config", str(cfg_file), "--iterations", "1", "--run-dir", str(run)])
    out = capsys.readouterr().out
    assert "resumed from" in out and "it     3 |" in out


def test_collected_student_latents_match_the_distillation_unroll(tmp_path: Path) -> None:
    # short episodes, so that the student columns see dones inside the rollout
    cfg = tiny_run(env={"num_envs": 14, "sim": {"episode_length_s": 0.2}})
    tr = Trainer(cfg, tmp_path, resume=False)
    tr.collect()  # a second rollout starts from a non-zero GRU state
    batch, _ = tr.collect()
    assert batch.dones[:, batch.student_ids].any()
    cols = batch.student_ids
    with torch.no_grad():
        z = tr.policy.student_sequence(
            batch.history, batch.depth, batch.proprio[:-1, cols], batch.hidden0,
            batch.dones[:, cols],
        )  # fmt: skip
    assert batch.hidden0.abs().sum() > 0
    torch.testing.assert_close(z, batch.student_latent, rtol=1e-4, atol=1e-5)


def test_the_trainers_levels_move_under_the_curriculum_rule_from_the_next_episode(
    tmp_path: Path,
) -> None:
    # 0.1 s episodes of standing robots at levels up to 5: each ends as a failure (it has
    # not covered half its commanded distance), and failures lower levels
    cfg = tiny_run(
        env={"num_envs": 12, "sim": {"episode_length_s": 0.1}},
        trainer={"max_initial_level": 5, "steps_per_env": 12},
    )
    tr = Trainer(cfg, tmp_path, resume=False)
    start = tr.env.level.copy()
    assert start.max() > 0
    _, info = tr.collect()
    assert info.outcomes and all(o.failure for o in info.outcomes)
    slots = {s.slot: s for s in tr.curriculum.slots}
    now = np.array([slots[int(s)].level for s in tr.slot_of_env])
    assert now.sum() < start.sum()
    # every env's running episode already has its slot's new level, and every outcome
    # went through the rule: none was ignored as stale
    np.testing.assert_array_equal(tr.env.level, now)
    counted = sum(c.episodes for c in tr.curriculum.counters.values())
    assert counted == len(info.outcomes) and not tr.curriculum.ignored
    # the levels persist with the checkpoints, and a resumed trainer continues from them
    tr.save()
    again = Trainer(cfg, tmp_path, resume=True)
    np.testing.assert_array_equal(again.env.level, now)


def test_a_bad_batch_is_skipped_and_a_full_disk_does_not_stop_training(
    tmp_path: Path, monkeypatch, capsys
) -> None:
    from cts.algorithms.cts_ppo import BadBatchError
    from cts.runners import inprocess

    cfg = tiny_run()
    tr = Trainer(cfg, tmp_path, resume=False)
    update, calls = tr.alg.update, []

    def first_batch_bad(batch):
        calls.append(1)
        if len(calls) == 1:
            raise BadBatchError("the update left critic.mean non-finite: undone")
        return update(batch)

    monkeypatch.setattr(tr.alg, "update", first_batch_bad)

    def full_disk(*args, **kwargs):
        raise inprocess.WriteError("checkpoints/model_000002.pt", OSError(28, "No space left"))

    monkeypatch.setattr(inprocess, "save_checkpoint", full_disk)
    history = tr.train(2)
    assert len(history) == 2 and tr.iteration == 2 and len(calls) == 3
    out = capsys.readouterr().out
    assert "skipped a batch: the update left critic.mean non-finite" in out
    assert "not saved at iteration 2" in out
