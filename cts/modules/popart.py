"""Per-task POPArt (van Hasselt et al., 2016): whitened value targets that keep their meaning.

For each task k the running first and second moments of the returns, mu_k and nu_k, are
exponential moving averages; sigma_k = sqrt(nu_k - mu_k^2). The critic head of task k
predicts the whitened value v~ and the value is V = sigma_k v~ + mu_k. When the statistics
move to (mu', sigma'), the head's output layer (w, b) is rescaled

    w' = w sigma / sigma',    b' = (sigma b + mu - mu') / sigma'

so that every unnormalised prediction V is unchanged ("preserving outputs precisely").
"""

from __future__ import annotations

import torch
from torch import nn

from cts.modules.batched_mlp import BatchedLinear

SIGMA_MIN = 1e-3  # floor on sigma_k, return units
SIGMA_MAX = 1e6


class PopArt(nn.Module):
    """Return statistics of K tasks (buffers ``mu``, ``nu``, ``count``, each [K])."""

    def __init__(self, k: int, beta: float) -> None:
        super().__init__()
        self.beta = beta
        self.register_buffer("mu", torch.zeros(k))
        self.register_buffer("nu", torch.ones(k))
        self.register_buffer("count", torch.zeros(k, dtype=torch.long))

    @property
    def sigma(self) -> torch.Tensor:
        """[K] standard deviation of the returns, floored at SIGMA_MIN."""
        return (self.nu - self.mu**2).clamp(SIGMA_MIN**2, SIGMA_MAX**2).sqrt()

    def normalize(self, returns: torch.Tensor, task: torch.Tensor) -> torch.Tensor:
        """Whitened returns (R - mu_k) / sigma_k, shaped like ``returns``."""
        return (returns - self.mu[task]) / self.sigma[task]

    def denormalize(self, whitened: torch.Tensor, task: torch.Tensor) -> torch.Tensor:
        """V = sigma_k v~ + mu_k, shaped like ``whitened``."""
        return whitened * self.sigma[task] + self.mu[task]

    @torch.no_grad()
    def update(self, returns: torch.Tensor, task: torch.Tensor, head: BatchedLinear) -> None:
        """Move the statistics of every task with at least two finite returns in ``returns``
        [M] (task ids [M]) by the EMA rate (the first such batch of a task sets them
        outright) and rescale the output layer ``head`` (weight [K, in, 1], bias [K, 1, 1])
        to preserve unnormalised outputs. Non-finite returns are left out."""
        k = self.mu.shape[0]
        finite = torch.isfinite(returns)
        returns, task = returns[finite], task[finite]
        n = torch.bincount(task, minlength=k)
        present = n > 1
        if not present.any():
            return
        n_f = n.clamp(min=1).to(returns.dtype)
        mean = torch.zeros(k, dtype=returns.dtype, device=returns.device)
        mean.index_add_(0, task, returns)
        sq = torch.zeros_like(mean).index_add_(0, task, returns**2)
        mean, sq = mean / n_f, sq / n_f
        beta = torch.where(self.count == 0, 1.0, self.beta).to(returns.dtype)
        beta = torch.where(present, beta, 0.0)
        old_mu, old_sigma = self.mu.clone(), self.sigma.clone()
        self.mu.mul_(1 - beta).add_(beta * mean)
        self.nu.mul_(1 - beta).add_(beta * sq)
        self.count.add_(n)
        new_sigma = self.sigma
        head.weight.mul_((old_sigma / new_sigma).view(k, 1, 1))
        head.bias.mul_(old_sigma.view(k, 1, 1)).add_((old_mu - self.mu).view(k, 1, 1))
        head.bias.div_(new_sigma.view(k, 1, 1))
