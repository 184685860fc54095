"""Sparse multi-critic: one value head per task over the teacher latent and proprioception.

    v~_k(z_t, o^p) = MLP_k(z_t (+) o^p)        whitened value of task k (POPArt)
    V(s)           = sigma_c v~_c + mu_c        a sample's value comes from its task c only

Each sample goes through its own task's head only (the samples of one task at a time), so
a head gets no gradient from other tasks' samples and no head computes values it discards.
``shared_critic`` keeps one head (and one set of return statistics) for all tasks: the
paper's single-critic ablation.
"""

from __future__ import annotations

import torch
from torch import nn

from cts.config import AlgorithmConfig, PolicyConfig
from cts.modules.batched_mlp import BatchedMLP
from cts.modules.cts_policy import NUM_TASKS
from cts.modules.popart import PopArt
from sim.obs_spec import PROPRIO_DIM


class MultiCritic(nn.Module):
    def __init__(self, cfg: PolicyConfig, alg: AlgorithmConfig) -> None:
        super().__init__()
        self.num_heads = 1 if cfg.shared_critic else NUM_TASKS
        self.heads = BatchedMLP(
            self.num_heads, cfg.latent_dim + PROPRIO_DIM, cfg.critic_hidden, 1, cfg.activation
        )
        self.popart = PopArt(self.num_heads, alg.popart_beta)

    def head_of(self, task: torch.Tensor) -> torch.Tensor:
        """Head index [B] of each sample's task [B]."""
        return torch.zeros_like(task) if self.num_heads == 1 else task

    def forward(self, z_t: torch.Tensor, proprio: torch.Tensor, task: torch.Tensor) -> torch.Tensor:
        """Whitened value [*B] of each sample from its task's head: z_t [*B, latent],
        normalised o^p [*B, 45], task [*B] int64 (training tasks only)."""
        x = torch.cat([z_t, proprio], dim=-1).reshape(-1, z_t.shape[-1] + proprio.shape[-1])
        head = self.head_of(task).reshape(-1)
        out = x.new_empty(x.shape[0])
        for k in torch.unique(head).tolist():
            idx = (head == k).nonzero().squeeze(1)
            out[idx] = self.heads.member(k, x[idx])[:, 0]
        return out.view(task.shape)

    def value(self, z_t: torch.Tensor, proprio: torch.Tensor, task: torch.Tensor) -> torch.Tensor:
        """Unnormalised value [B] (return units)."""
        return self.popart.denormalize(self(z_t, proprio, task), self.head_of(task))

    def update_statistics(self, returns: torch.Tensor, task: torch.Tensor) -> None:
        """POPArt step on returns [M] of tasks [M], preserving unnormalised outputs."""
        self.popart.update(returns, self.head_of(task), self.heads.layers[-1])

    def whiten(self, returns: torch.Tensor, task: torch.Tensor) -> torch.Tensor:
        return self.popart.normalize(returns, self.head_of(task))
