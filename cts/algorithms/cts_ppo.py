"""CTS-MoE update: concurrent teacher-student PPO with a sparse multi-critic, per-task POPArt,
MoE auxiliary losses, and distillation of the student encoder (the paper's Appendix A).

One call of ``CTSPPO.update(batch)`` takes one rollout batch and changes the weights:

1. values  V(s) = sigma_c v~_c(z_t, o^p) + mu_c from the current critic, for T + 1 rows;
   a timeout adds gamma V(s_t) to its reward (rsl-rl's bootstrap), a termination does not.
2. GAE     delta_t = r_t + gamma V(s_t+1)(1 - d_t) - V(s_t),
           A_t = delta_t + gamma lambda (1 - d_t) A_t+1,     R_t = A_t + V(s_t).
3. POPArt  per-task moments of R move (EMA) and each head's output layer is rescaled so
           that V is unchanged; whitened targets R~ = (R - mu_c) / sigma_c.
4. A~      advantages normalised per group (teacher / student) and per task.
5. PPO     for each epoch and mini-batch:
           rho = pi(a | z, o^p) / pi_old(a | z, o^p), with z = psi_t(s) for teacher samples
           (gradient into psi_t) and the stored z_s for student samples (no gradient into
           psi_s); L_PPO,g = -mean_g min(rho A~, clip(rho, 1 - eps, 1 + eps) A~) for each
           group g; L_value = 1/N sum_k E_k[Huber(v~_k, R~)];
           L = L_PPO,t + L_PPO,s + c_v L_value - c_e H[pi]
               + c_ent L_ent + c_bal L_bal + c_l L_l     (router: Eq. moe_aux)
           and the adaptive-KL learning rate (rsl-rl's rule) after each mini-batch.
6. distill L_MSE = c_b mean over student samples of ||psi_s(o) - sg(psi_t(s))||^2, the GRU
           unrolled over each env's T steps from its state at the rollout's start; only
           psi_s is in this optimiser.

Student latents inside the PPO epochs are the ones stored at act time. psi_s gets no PPO
gradient and only changes in step 6, after the epochs, so recomputing z_s would give the same
values at the cost of a CNN and GRU pass per mini-batch; the stored latent is also exactly the
input the behaviour policy's log-probability was computed with, including when a batch comes
from an actor a few policy versions behind.

The critic sees z_t for every sample. For teacher samples the value loss reaches psi_t; for
student samples z_t is detached, so that psi_t is shaped by the teacher group's losses only.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, fields
from typing import Any

import torch
from torch import nn
from torch.nn import functional as F  # noqa: N812

from cts.config import AlgorithmConfig, RunConfig
from cts.modules.critic import MultiCritic
from cts.modules.cts_policy import NUM_TASKS, CTSPolicy
from cts.storage.checkpoint import non_finite_keys
from cts.storage.rollout import RolloutBatch

LR_MIN, LR_MAX = 1e-5, 1e-2  # adaptive-KL learning-rate bounds (rsl-rl's)
log = logging.getLogger(__name__)


def _clone_tensors(tree: Any) -> Any:
    """``tree`` (nested dicts, lists, tuples) with every tensor cloned."""
    if isinstance(tree, torch.Tensor):
        return tree.detach().clone()
    if isinstance(tree, dict):
        return {k: _clone_tensors(v) for k, v in tree.items()}
    if isinstance(tree, (list, tuple)):
        return type(tree)(_clone_tensors(v) for v in tree)
    return tree


def _float_tensors(tree: Any, out: list[torch.Tensor]) -> list[torch.Tensor]:
    if isinstance(tree, torch.Tensor):
        if tree.is_floating_point() and tree.numel():
            out.append(tree)
    elif isinstance(tree, dict):
        for v in tree.values():
            _float_tensors(v, out)
    elif isinstance(tree, (list, tuple)):
        for v in tree:
            _float_tensors(v, out)
    return out


def _all_finite(tree: Any) -> bool:
    """Whether every float tensor in ``tree`` is finite, in one fused pass (a norm is NaN
    or infinite iff a value is, or the values are too large to square in float32)."""
    tensors = _float_tensors(tree, [])
    return not tensors or bool(torch.stack(torch._foreach_norm(tensors)).isfinite().all())


class BadBatchError(ValueError):
    """A batch left the policy, the critic, POPArt or a normaliser non-finite; the update
    was undone."""


STEP = {"step_mean": True}  # UpdateStats field metadata: see the class
LOSS = {"loss": True}


@dataclass
class UpdateStats:
    """What one update did (means over its mini-batches). Fields marked ``STEP`` are a
    PPO step's outputs, averaged over the steps taken; ``LOSS`` marks the losses that the
    report shows under ``learner_loss{loss=<name>}``."""

    surrogate_teacher: float = field(default=0.0, metadata=STEP | LOSS)
    surrogate_student: float = field(default=0.0, metadata=STEP | LOSS)
    value_loss: float = field(default=0.0, metadata=STEP | LOSS)
    entropy: float = field(default=0.0, metadata=STEP | LOSS)
    router_entropy: float = field(default=0.0, metadata=STEP)
    balance_loss: float = field(default=0.0, metadata=STEP | LOSS)
    logit_loss: float = field(default=0.0, metadata=STEP | LOSS)
    kl: float = field(default=0.0, metadata=STEP)
    distill_loss: float = field(default=0.0, metadata=LOSS)
    learning_rate: float = 0.0
    skipped_steps: int = 0  # optimiser steps skipped for a non-finite loss or gradient
    value_loss_per_task: list[float] = field(default_factory=list)
    expert_usage_per_task: list[list[float]] = field(default_factory=list)  # [task][expert]


def stats_marked(mark: dict[str, bool]) -> tuple[str, ...]:
    """The names of the ``UpdateStats`` fields that carry ``mark``, in field order."""
    key = next(iter(mark))
    return tuple(f.name for f in fields(UpdateStats) if f.metadata.get(key))


def router_losses(logits: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The paper's MoE auxiliary losses from router logits l [B, E], with p = softmax(l):
    L_ent = E[-sum_i p_i log p_i], L_bal = E * sum_i E[p_i]^2, L_l = E[||l||^2]."""
    logp = torch.log_softmax(logits, dim=-1)
    p = logp.exp()
    ent = -(p * logp).sum(-1).mean()
    bal = logits.shape[-1] * (p.mean(0) ** 2).sum()
    return ent, bal, (logits**2).sum(-1).mean()


def normalize_per_group(x: torch.Tensor, *groups: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """x [M] whitened (zero mean, unit std) within each combination of the int ``groups``
    [M] (e.g. group x task); a cell of one sample becomes 0."""
    key = torch.zeros_like(groups[0])
    for g in groups:
        key = key * (int(g.max()) + 1) + g
    _, cell = torch.unique(key, return_inverse=True)
    c = int(cell.max()) + 1
    n = torch.bincount(cell, minlength=c).to(x.dtype)
    mean = torch.zeros(c, dtype=x.dtype, device=x.device).index_add_(0, cell, x) / n
    dev = x - mean[cell]
    var = torch.zeros_like(mean).index_add_(0, cell, dev**2) / n
    return dev / (var[cell].sqrt() + eps)


def per_task_mean(x: torch.Tensor, task: torch.Tensor) -> torch.Tensor:
    """(1 / N) sum_k mean of x [M] over the samples of task k, over the N tasks present."""
    n = torch.bincount(task, minlength=NUM_TASKS)
    sums = torch.zeros(NUM_TASKS, dtype=x.dtype, device=x.device).index_add_(0, task, x)
    present = n > 0
    return (sums[present] / n[present]).mean()


class CTSPPO:
    """The learner's algorithm: holds the policy, the critic and both optimisers."""

    def __init__(self, cfg: RunConfig, device: torch.device | str = "cpu") -> None:
        self.cfg = cfg
        self.alg: AlgorithmConfig = cfg.algorithm
        self.device = torch.device(device)
        self.policy = CTSPolicy(cfg.policy, cfg.env).to(self.device)
        self.critic = MultiCritic(cfg.policy, cfg.algorithm).to(self.device)
        self.learning_rate = self.alg.learning_rate
        rl_params = [
            *self.policy.teacher.parameters(),
            *self.policy.actor.parameters(),
            *self.policy.distribution.parameters(),
            *self.critic.parameters(),
        ]
        self.optimizer = torch.optim.Adam(rl_params, lr=self.learning_rate, fused=True)
        self.distill_optimizer = torch.optim.Adam(
            self.policy.student.parameters(), lr=self.alg.distill_learning_rate, fused=True
        )
        self.skipped_total = 0  # optimiser steps skipped since start

    # ------------------------------------------------------------------ one update
    def update(self, batch: RolloutBatch) -> UpdateStats:
        """Validate ``batch``, then PPO epochs and distillation; returns what happened.
        (``validate`` refuses non-finite values.) Raises ``BadBatchError`` for a batch whose
        update left any weight, optimiser moment, POPArt statistic or normaliser non-finite: that
        update is undone first, so a bad batch changes nothing."""
        batch.validate(self.cfg)
        b = batch.to(self.device)
        before = _clone_tensors(self.state_dict())
        stats = self._update(b)
        after = self.state_dict()
        if not _all_finite(after):
            self.load_state_dict(before)
            bad = non_finite_keys(after) or ["a tensor whose norm overflows float32"]
            raise BadBatchError(f"the update left {', '.join(bad[:5])} non-finite: undone")
        return stats

    def _update(self, b: RolloutBatch) -> UpdateStats:
        stats = UpdateStats()
        returns, advantages = self._returns_and_advantages(b)
        self._ppo_epochs(b, returns, advantages, stats)
        self._distill(b, stats)
        self.policy.update_normalization(b.proprio[:-1], b.privileged[:-1], b.heightmap[:-1])
        stats.learning_rate = self.learning_rate
        self.skipped_total += stats.skipped_steps
        if stats.skipped_steps:
            log.warning(
                "skipped %d optimiser steps with a non-finite loss or gradient (%d so far); "
                "their weights are unchanged", stats.skipped_steps, self.skipped_total,
            )  # fmt: skip
        return stats

    # ------------------------------------------------------------------ steps 1-4
    @torch.no_grad()
    def _values(self, b: RolloutBatch) -> torch.Tensor:
        """V(s) [T + 1, N] (return units) from the current teacher encoder and critic."""
        p = self.policy
        z_t = p.teacher_latent(b.privileged, b.heightmap, b.task)
        return self.critic.value(z_t, p.proprio_norm(b.proprio), b.task)

    @torch.no_grad()
    def _returns_and_advantages(self, b: RolloutBatch) -> tuple[torch.Tensor, torch.Tensor]:
        """Returns R [T, N] and normalised advantages A~ [T, N]; updates POPArt."""
        gamma, lam = self.alg.gamma, self.alg.lam
        values = self._values(b)
        rewards = b.rewards + gamma * values[:-1] * b.timeouts
        not_done = (~b.dones).to(rewards.dtype)
        advantages = torch.zeros_like(rewards)
        gae = torch.zeros_like(rewards[0])
        for t in reversed(range(b.num_steps)):
            delta = rewards[t] + gamma * values[t + 1] * not_done[t] - values[t]
            gae = delta + gamma * lam * not_done[t] * gae
            advantages[t] = gae
        returns = advantages + values[:-1]
        task = b.task[:-1]
        self.critic.update_statistics(returns.flatten(), task.flatten())
        adv = normalize_per_group(advantages.flatten(), b.student.flatten().long(), task.flatten())
        return returns, adv.view_as(advantages)

    # ------------------------------------------------------------------ step 5
    def _ppo_epochs(
        self, b: RolloutBatch, returns: torch.Tensor, advantages: torch.Tensor, s: UpdateStats
    ) -> None:
        t, n = b.num_steps, b.num_envs
        m = t * n
        flat = {
            "proprio": b.proprio[:-1].reshape(m, -1),
            "privileged": b.privileged[:-1].reshape(m, -1),
            "heightmap": b.heightmap[:-1].reshape(m, -1),
            "task": b.task[:-1].reshape(m),
            "student": b.student.reshape(m),
            "actions": b.actions.reshape(m, -1),
            "log_prob": b.log_prob.reshape(m),
            "mean": b.action_mean.reshape(m, -1),
            "std": b.action_std.reshape(m, -1),
            "adv": advantages.reshape(m),
            "target": self.critic.whiten(returns, b.task[:-1]).reshape(m),
        }
        # the act-time student latents, scattered to their flat sample positions
        z_s = torch.zeros(t, n, self.cfg.policy.latent_dim, device=self.device)
        z_s[:, b.student_ids] = b.student_latent
        flat["z_s"] = z_s.reshape(m, -1)
        size = m // self.alg.num_mini_batches
        usage = torch.zeros(NUM_TASKS, self.cfg.policy.num_experts, device=self.device)
        usage_n = torch.zeros(NUM_TASKS, device=self.device)
        vl_task = torch.zeros(NUM_TASKS, device=self.device)
        steps = 0
        for _ in range(self.alg.num_epochs):
            perm = torch.randperm(m, device=self.device)
            for i in range(self.alg.num_mini_batches):
                idx = perm[i * size : (i + 1) * size]
                mb = {k: v[idx] for k, v in flat.items()}
                out = self._ppo_step(mb)
                steps += 1
                if out is None:
                    s.skipped_steps += 1
                    continue
                for name in stats_marked(STEP):
                    setattr(s, name, getattr(s, name) + out[name])
                usage.index_add_(0, mb["task"], out["probs"])
                usage_n += torch.bincount(mb["task"], minlength=NUM_TASKS)
                vl_task += out["value_loss_per_task"]
        done = max(steps - s.skipped_steps, 1)
        for name in stats_marked(STEP):
            setattr(s, name, getattr(s, name) / done)
        s.value_loss_per_task = (vl_task / done).tolist()
        s.expert_usage_per_task = (usage / usage_n.clamp(min=1).unsqueeze(1)).tolist()

    def _ppo_step(self, mb: dict[str, torch.Tensor]) -> dict | None:
        """One optimiser step on a mini-batch; None (weights untouched) when the loss or the
        gradient is not finite."""
        alg, p = self.alg, self.policy
        student = mb["student"]
        teacher = ~student
        z_t = p.teacher_latent(mb["privileged"], mb["heightmap"], mb["task"])
        z = torch.where(student.unsqueeze(1), mb["z_s"], z_t)  # actor input
        mean, logits, _ = p.action_mean(z, mb["proprio"])
        p.distribution.update(mean)
        log_prob = p.distribution.log_prob(mb["actions"])
        entropy = p.distribution.entropy.mean()

        ratio = torch.exp(log_prob - mb["log_prob"])
        adv = mb["adv"]
        surr = -torch.min(ratio * adv, ratio.clamp(1 - alg.clip, 1 + alg.clip) * adv)
        l_teacher = surr[teacher].mean() if teacher.any() else surr.sum() * 0
        l_student = surr[student].mean() if student.any() else surr.sum() * 0

        z_critic = torch.where(student.unsqueeze(1), z_t.detach(), z_t)
        v = self.critic(z_critic, p.proprio_norm(mb["proprio"]), mb["task"])
        huber = F.huber_loss(v, mb["target"], reduction="none", delta=alg.huber_delta)
        l_value = per_task_mean(huber, mb["task"])

        ent, bal, l_logit = router_losses(logits)
        loss = (
            l_teacher + l_student + alg.value_coef * l_value - alg.entropy_coef * entropy
            + alg.router_entropy_coef * ent + alg.balance_coef * bal + alg.logit_coef * l_logit
        )  # fmt: skip

        if not torch.isfinite(loss):
            return None  # before the learning-rate step: a skipped step changes nothing
        kl = self._adapt_learning_rate(mb["mean"], mb["std"], mean.detach())
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        params = [q for g in self.optimizer.param_groups for q in g["params"]]
        norm = nn.utils.clip_grad_norm_(params, alg.max_grad_norm)
        if not torch.isfinite(norm):
            self.optimizer.zero_grad(set_to_none=True)
            return None
        self.optimizer.step()
        with torch.no_grad():
            n = torch.bincount(mb["task"], minlength=NUM_TASKS).clamp(min=1)
            vt = torch.zeros(NUM_TASKS, device=self.device).index_add_(0, mb["task"], huber)
            probs = torch.softmax(logits, -1)
        losses = {
            "surrogate_teacher": l_teacher, "surrogate_student": l_student, "value_loss": l_value,
            "entropy": entropy, "router_entropy": ent, "balance_loss": bal, "logit_loss": l_logit,
        }  # fmt: skip
        return {
            **{k: float(v.detach()) for k, v in losses.items()},
            "kl": kl, "probs": probs, "value_loss_per_task": (vt / n).detach(),
        }  # fmt: skip

    @torch.no_grad()
    def _adapt_learning_rate(
        self, old_mean: torch.Tensor, old_std: torch.Tensor, mean: torch.Tensor
    ) -> float:
        """KL(pi_old || pi) over the mini-batch; rsl-rl's adaptive rule: lr / 1.5 above
        2 x desired KL, lr x 1.5 below half of it, within [1e-5, 1e-2]."""
        std = self.policy.distribution.std.detach().expand_as(mean)
        kl = (
            torch.log(std / old_std)
            + (old_std**2 + (old_mean - mean) ** 2) / (2.0 * std**2)
            - 0.5
        ).sum(-1).mean()  # fmt: skip
        if self.alg.schedule == "adaptive" and torch.isfinite(kl):
            if kl > 2.0 * self.alg.desired_kl:
                self.learning_rate = max(LR_MIN, self.learning_rate / 1.5)
            elif 0.0 < kl < 0.5 * self.alg.desired_kl:
                self.learning_rate = min(LR_MAX, self.learning_rate * 1.5)
            for g in self.optimizer.param_groups:
                g["lr"] = self.learning_rate
        return float(kl)

    # ------------------------------------------------------------------ step 6
    def _distill(self, b: RolloutBatch, s: UpdateStats) -> None:
        """Student encoder regression onto the detached teacher latents of the student
        group's trajectories; the GRU unrolls each env's T steps from ``hidden0``."""
        if b.student_ids.numel() == 0 or not b.student.any():
            return
        p, cols = self.policy, b.student_ids
        with torch.no_grad():
            target = p.teacher_latent(
                b.privileged[:-1, cols], b.heightmap[:-1, cols], b.task[:-1, cols]
            )
        mask = b.student[:, cols].to(target.dtype)  # [T, S]
        n_mb = min(self.alg.distill_mini_batches, cols.numel())
        losses, steps = [], 0
        for _ in range(self.alg.distill_epochs):
            for part in torch.randperm(cols.numel(), device=self.device).chunk(n_mb):
                c = cols[part]
                z_s = p.student_sequence(
                    b.history[:, part], b.depth[:, part], b.proprio[:-1, c], b.hidden0[part],
                    b.dones[:, c],
                )  # fmt: skip
                sq = ((z_s - target[:, part]) ** 2).sum(-1)  # [T, S_mb]
                w = mask[:, part]
                loss = self.alg.behavior_coef * (sq * w).sum() / w.sum().clamp(min=1.0)
                steps += 1
                if not torch.isfinite(loss):
                    s.skipped_steps += 1
                    continue
                self.distill_optimizer.zero_grad(set_to_none=True)
                loss.backward()
                norm = nn.utils.clip_grad_norm_(p.student.parameters(), self.alg.max_grad_norm)
                if not torch.isfinite(norm):
                    self.distill_optimizer.zero_grad(set_to_none=True)
                    s.skipped_steps += 1
                    continue
                self.distill_optimizer.step()
                losses.append(float(loss.detach()))
        s.distill_loss = sum(losses) / len(losses) if losses else 0.0

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict:
        """Everything needed to continue exactly (tensors and plain values only)."""
        return {
            "policy": self.policy.state_dict(),
            "critic": self.critic.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "distill_optimizer": self.distill_optimizer.state_dict(),
            "learning_rate": self.learning_rate,
            "skipped_total": self.skipped_total,
        }

    def load_state_dict(self, state: dict) -> None:
        self.policy.load_state_dict(state["policy"])
        self.critic.load_state_dict(state["critic"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.distill_optimizer.load_state_dict(state["distill_optimizer"])
        self.learning_rate = float(state["learning_rate"])
        for g in self.optimizer.param_groups:
            g["lr"] = self.learning_rate
        self.skipped_total = int(state["skipped_total"])
