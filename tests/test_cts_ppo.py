"""CTS-MoE update: gradient isolation, POPArt, auxiliary losses, advantages, distillation,
bad input."""

from __future__ import annotations

import math

import pytest
import torch
from batches import random_batch, small_config

from common.tasks import TRAIN_TASKS
from cts.algorithms.cts_ppo import (
    CTSPPO,
    BadBatchError,
    UpdateStats,
    normalize_per_group,
    router_losses,
)
from cts.modules.critic import MultiCritic
from cts.modules.cts_policy import CTSPolicy
from cts.storage.checkpoint import non_finite_keys
from cts.storage.rollout import BatchError


def grads_are_none(module: torch.nn.Module) -> bool:
    return all(p.grad is None for p in module.parameters())


def snapshot(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def same(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> bool:
    return all(torch.equal(a[k], b[k]) for k in a)


# --- gradient isolation ---------------------------------------------------------------------


def test_ppo_losses_give_the_student_encoder_no_gradient() -> None:
    torch.manual_seed(0)
    alg = CTSPPO(small_config())
    b = random_batch(alg.cfg)
    before = snapshot(alg.policy.student)
    returns, adv = alg._returns_and_advantages(b)
    stats = UpdateStats()
    alg._ppo_epochs(b, returns, adv, stats)
    assert stats.skipped_steps == 0 and stats.surrogate_student != 0.0
    assert grads_are_none(alg.policy.student)
    assert same(before, snapshot(alg.policy.student))
    # ... while the teacher encoder, the router and the experts did learn
    assert not grads_are_none(alg.policy.teacher) and not grads_are_none(alg.policy.actor)


def test_student_group_surrogate_reaches_the_actor_but_not_either_encoder() -> None:
    torch.manual_seed(0)
    alg = CTSPPO(small_config())
    b = random_batch(alg.cfg, n=6, s=6)  # every env is a student
    m = b.num_steps * b.num_envs
    mb = {
        "proprio": b.proprio[:-1].reshape(m, -1), "privileged": b.privileged[:-1].reshape(m, -1),
        "heightmap": b.heightmap[:-1].reshape(m, -1), "task": b.task[:-1].reshape(m),
        "student": b.student.reshape(m), "actions": b.actions.reshape(m, -1),
        "log_prob": b.log_prob.reshape(m), "mean": b.action_mean.reshape(m, -1),
        "std": b.action_std.reshape(m, -1), "adv": torch.randn(m), "target": torch.randn(m),
        "z_s": b.student_latent.reshape(m, -1),
    }  # fmt: skip
    teacher = snapshot(alg.policy.teacher)
    assert alg._ppo_step(mb) is not None
    assert not grads_are_none(alg.policy.actor)
    assert grads_are_none(alg.policy.student)
    assert all(p.grad is None or not p.grad.any() for p in alg.policy.teacher.parameters())
    assert same(teacher, snapshot(alg.policy.teacher))


def test_a_critic_head_gets_no_gradient_from_other_tasks() -> None:
    cfg = small_config()
    critic = MultiCritic(cfg.policy, cfg.algorithm)
    z, o = torch.randn(40, cfg.policy.latent_dim), torch.randn(40, 45)
    task = torch.full((40,), 2)
    critic(z, o, task).pow(2).sum().backward()
    for layer in critic.heads.layers:
        for k in range(len(TRAIN_TASKS)):
            norm = float(layer.weight.grad[k].abs().sum() + layer.bias.grad[k].abs().sum())
            assert (norm > 0) == (k == 2), (k, norm)


def test_distillation_gives_the_teacher_no_gradient_and_lowers_the_mse() -> None:
    torch.manual_seed(0)
    alg = CTSPPO(small_config(algorithm={"distill_epochs": 1}))
    b = random_batch(alg.cfg, t=6, n=8, s=4)
    teacher, actor = snapshot(alg.policy.teacher), snapshot(alg.policy.actor)

    def mse() -> float:
        p, cols = alg.policy, b.student_ids
        with torch.no_grad():
            target = p.teacher_latent(
                b.privileged[:-1, cols], b.heightmap[:-1, cols], b.task[:-1, cols]
            )
            z = p.student_sequence(
                b.history, b.depth, b.proprio[:-1, cols], b.hidden0, b.dones[:, cols]
            )
        return float(((z - target) ** 2).sum(-1).mean())

    start = mse()
    for _ in range(30):
        alg._distill(b, UpdateStats())
    assert mse() < 0.5 * start
    assert grads_are_none(alg.policy.teacher) and grads_are_none(alg.policy.actor)
    assert same(teacher, snapshot(alg.policy.teacher)) and same(actor, snapshot(alg.policy.actor))


def test_distillation_unroll_restarts_the_gru_after_a_done() -> None:
    cfg = small_config()
    policy = CTSPolicy(cfg.policy, cfg.env)
    b = random_batch(cfg, t=6, n=4, s=2)
    dones = torch.zeros(6, 2, dtype=torch.bool)
    dones[2, 0] = True  # env 0's episode ends at step 2
    h0 = torch.randn(2, cfg.policy.gru_hidden)
    with torch.no_grad():
        z = policy.student_sequence(b.history, b.depth, b.proprio[:-1, :2], h0, dones)
        # a fresh start at step 3 from a zero state gives the same latents for env 0
        fresh = policy.student_sequence(
            b.history[3:, :1], b.depth[3:, :1], b.proprio[3:-1, :1], torch.zeros(1, 16),
            dones[3:, :1],
        )  # fmt: skip
    torch.testing.assert_close(z[3:, 0], fresh[:, 0])


# --- POPArt ---------------------------------------------------------------------------------


def test_popart_update_preserves_unnormalised_values() -> None:
    torch.manual_seed(0)
    cfg = small_config()
    critic = MultiCritic(cfg.policy, cfg.algorithm)
    z, o = torch.randn(300, cfg.policy.latent_dim), torch.randn(300, 45)
    task = torch.randint(0, 6, (300,))
    scale = torch.tensor([1.0, 10.0, 100.0, 0.1, 3.0, 30.0])
    for step in range(4):  # the first update sets the statistics, later ones move them
        before = critic.value(z, o, task).detach()
        returns = torch.randn(300) * scale[task] + 5.0 * task + step
        critic.update_statistics(returns, task)
        torch.testing.assert_close(critic.value(z, o, task), before, rtol=1e-5, atol=1e-5)
    assert critic.popart.sigma.min() > 0.05


def test_whitened_targets_have_zero_mean_and_unit_std_per_task() -> None:
    cfg = small_config()
    critic = MultiCritic(cfg.policy, cfg.algorithm)
    task = torch.arange(600) % 6
    returns = torch.randn(600) * (task + 1.0) ** 2 - 7.0 * task
    critic.update_statistics(returns, task)
    white = critic.whiten(returns, task)
    for k in range(6):
        assert abs(float(white[task == k].mean())) < 1e-4
        assert float(white[task == k].std(unbiased=False)) == pytest.approx(1.0, abs=1e-3)


def test_popart_moves_statistics_by_the_ema_rate() -> None:
    cfg = small_config(algorithm={"popart_beta": 0.25})
    critic = MultiCritic(cfg.policy, cfg.algorithm)
    task = torch.zeros(4, dtype=torch.long)
    critic.update_statistics(torch.full((4,), 2.0), task)  # first: set outright
    critic.update_statistics(torch.full((4,), 6.0), task)
    assert float(critic.popart.mu[0]) == pytest.approx(0.75 * 2.0 + 0.25 * 6.0)
    assert float(critic.popart.mu[1]) == 0.0  # a task without samples stays put


def test_shared_critic_has_one_head_for_all_tasks() -> None:
    cfg = small_config(policy={"shared_critic": True})
    critic = MultiCritic(cfg.policy, cfg.algorithm)
    assert critic.heads.layers[0].weight.shape[0] == 1
    z, o = torch.randn(5, cfg.policy.latent_dim), torch.randn(5, 45)
    v = critic(z, o, torch.arange(5))
    torch.testing.assert_close(v, critic(z, o, torch.zeros(5, dtype=torch.long)))


# --- auxiliary losses and advantages --------------------------------------------------------


def test_router_losses_equal_hand_computed_values() -> None:
    p = torch.tensor([[0.7, 0.2, 0.1], [0.1, 0.1, 0.8]])
    logits = torch.log(p) + torch.tensor([[1.0], [-2.0]])  # softmax(logits) = p
    ent, bal, l2 = router_losses(logits)
    h0 = -(0.7 * math.log(0.7) + 0.2 * math.log(0.2) + 0.1 * math.log(0.1))
    h1 = -(0.1 * math.log(0.1) * 2 + 0.8 * math.log(0.8))
    assert float(ent) == pytest.approx((h0 + h1) / 2, rel=1e-5)
    assert float(bal) == pytest.approx(3 * (0.4**2 + 0.15**2 + 0.45**2), rel=1e-5)
    assert float(l2) == pytest.approx(float((logits**2).sum(1).mean()), rel=1e-6)
    uniform = router_losses(torch.zeros(4, 3))
    assert float(uniform[1]) == pytest.approx(1.0)  # balanced usage: E * E * (1/E)^2
    assert float(uniform[0]) == pytest.approx(math.log(3))


def test_advantages_are_normalised_per_group_and_task() -> None:
    g = torch.Generator().manual_seed(0)
    group = torch.randint(0, 2, (2000,), generator=g)
    task = torch.randint(0, 6, (2000,), generator=g)
    x = torch.randn(2000, generator=g) * (1 + 10 * task) + 50 * group - 3 * task
    out = normalize_per_group(x, group, task)
    for gi in range(2):
        for k in range(6):
            sel = (group == gi) & (task == k)
            assert abs(float(out[sel].mean())) < 1e-4
            assert float(out[sel].std(unbiased=False)) == pytest.approx(1.0, abs=1e-3)


# --- a whole update, and bad input ----------------------------------------------------------


def test_update_reports_losses_usage_and_learning_rate() -> None:
    torch.manual_seed(0)
    alg = CTSPPO(small_config())
    stats = alg.update(random_batch(alg.cfg))
    assert stats.skipped_steps == 0 and stats.distill_loss > 0
    usage = torch.tensor(stats.expert_usage_per_task)
    assert usage.shape == (len(TRAIN_TASKS), alg.cfg.policy.num_experts)
    torch.testing.assert_close(usage.sum(1), torch.ones(len(TRAIN_TASKS)))
    assert 1e-5 <= stats.learning_rate <= 1e-2
    assert len(stats.value_loss_per_task) == len(TRAIN_TASKS)


@pytest.mark.parametrize(
    ("field", "corrupt", "message"),
    [
        ("rewards", lambda b: b.rewards.__setitem__((0, 0), float("nan")), "rewards: 1 non-finite"),
        ("depth", lambda b: setattr(b, "depth", b.depth[:, :, :-1]), "depth: shape"),
        ("task", lambda b: b.task.__setitem__((1, 2), 7), "task: ids [7]"),
        ("actions", lambda b: setattr(b, "actions", b.actions.double()), "actions: dtype"),
        ("student", lambda b: b.student.__setitem__((0, 9), True), "outside the student_ids"),
    ],
)
def test_bad_batches_are_rejected_before_the_optimiser(field: str, corrupt, message: str) -> None:
    alg = CTSPPO(small_config())
    b = random_batch(alg.cfg)
    corrupt(b)
    before = snapshot(alg.policy), snapshot(alg.critic)
    with pytest.raises(BatchError, match=message.replace("[", r"\[").replace("]", r"\]")) as err:
        alg.update(b)
    reasons = {"rewards": "non_finite", "depth": "shape", "task": "unknown_task",
               "actions": "dtype", "student": "student_columns"}  # fmt: skip
    assert err.value.reason == reasons[field]
    assert same(before[0], snapshot(alg.policy)) and same(before[1], snapshot(alg.critic))


def test_gae_with_timeouts_and_terminations_matches_a_hand_loop() -> None:
    torch.manual_seed(0)
    alg = CTSPPO(small_config())
    b = random_batch(alg.cfg, t=10, n=6, s=2)
    values = alg._values(b)  # [T + 1, N]
    returns, _ = alg._returns_and_advantages(b)
    gamma, lam = alg.alg.gamma, alg.alg.lam
    for j in range(b.num_envs):
        gae, want = 0.0, [0.0] * b.num_steps
        for t in reversed(range(b.num_steps)):
            r = float(b.rewards[t, j])
            if b.timeouts[t, j]:
                r += gamma * float(values[t, j])  # bootstrap the cut-off episode
            nxt = 0.0 if b.dones[t, j] else float(values[t + 1, j])
            delta = r + gamma * nxt - float(values[t, j])
            gae = delta + (0.0 if b.dones[t, j] else gamma * lam * gae)
            want[t] = gae + float(values[t, j])
        torch.testing.assert_close(returns[:, j], torch.tensor(want), rtol=1e-4, atol=1e-5)


def test_a_nan_loss_skips_the_step_logs_it_and_keeps_the_weights(monkeypatch, caplog) -> None:
    import cts.algorithms.cts_ppo as module

    torch.manual_seed(0)
    alg = CTSPPO(small_config())
    nan = torch.tensor(float("nan"))
    monkeypatch.setattr(module, "router_losses", lambda logits: (nan, nan, nan))
    before, lr = snapshot(alg.policy.actor), alg.learning_rate
    with caplog.at_level("WARNING"):
        stats = alg.update(random_batch(alg.cfg))
    steps = alg.cfg.algorithm.num_epochs * alg.cfg.algorithm.num_mini_batches
    assert stats.skipped_steps == steps and alg.learning_rate == lr
    assert same(before, snapshot(alg.policy.actor))
    assert f"skipped {steps} optimiser steps" in caplog.text


def test_a_non_finite_gradient_skips_the_step_and_keeps_the_weights() -> None:
    torch.manual_seed(0)
    alg = CTSPPO(small_config())
    b = random_batch(alg.cfg)
    b.actions[:] = 1e30  # finite, but its log-probability overflows to -inf
    hidden = alg.critic.heads.layers[:-1]  # the output layer is POPArt's to rescale
    before = snapshot(alg.policy.actor), snapshot(hidden)
    stats = alg.update(b)
    cfg = alg.cfg.algorithm
    assert stats.skipped_steps == cfg.num_epochs * cfg.num_mini_batches
    assert alg.skipped_total == stats.skipped_steps
    assert same(before[0], snapshot(alg.policy.actor))
    assert same(before[1], snapshot(hidden))


def test_a_batch_that_breaks_the_statistics_is_undone_and_the_next_update_is_normal() -> None:
    """Finite rewards of 1e36 overflow POPArt's second moment: the update raises
    ``BadBatchError`` and leaves every weight, moment and statistic as it was."""
    cfg = small_config()
    alg = CTSPPO(cfg)
    alg.update(random_batch(cfg, seed=1))
    before = {k: v.clone() for k, v in alg.critic.state_dict().items()}
    policy = {k: v.clone() for k, v in alg.policy.state_dict().items()}
    huge = random_batch(cfg, seed=2)
    huge.rewards.fill_(1e36)
    with pytest.raises(BadBatchError, match="non-finite"):
        alg.update(huge)
    assert all(torch.equal(before[k], v) for k, v in alg.critic.state_dict().items())
    assert all(torch.equal(policy[k], v) for k, v in alg.policy.state_dict().items())
    stats = alg.update(random_batch(cfg, seed=3))
    assert math.isfinite(stats.value_loss) and stats.skipped_steps == 0
    assert non_finite_keys(alg.state_dict()) == []
