"""K independent MLPs evaluated as one batched operation (experts, critic heads)."""

from __future__ import annotations

import itertools
import math

import torch
from rsl_rl.utils import resolve_nn_activation
from torch import nn


class BatchedLinear(nn.Module):
    """K linear layers: weight [K, in, out], bias [K, 1, out], initialised as ``nn.Linear``."""

    def __init__(self, k: int, in_dim: int, out_dim: int) -> None:
        super().__init__()
        bound = 1.0 / math.sqrt(in_dim)
        self.weight = nn.Parameter(torch.empty(k, in_dim, out_dim).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(k, 1, out_dim).uniform_(-bound, bound))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """[B, in] (the same input for every layer) or [K, B, in] -> [K, B, out]."""
        if x.dim() == 2:
            x = x.expand(self.weight.shape[0], -1, -1)
        return torch.baddbmm(self.bias, x, self.weight)


class BatchedMLP(nn.Module):
    """K MLPs of the same shape: [*B, in] -> [K, *B, out]; hidden layers use ``activation``,
    the output layer is linear (``self.layers[-1]``, rescaled by POPArt for critic heads)."""

    def __init__(
        self, k: int, in_dim: int, hidden: tuple[int, ...], out_dim: int, activation: str
    ) -> None:
        super().__init__()
        dims = [in_dim, *hidden, out_dim]
        self.layers = nn.ModuleList(BatchedLinear(k, a, b) for a, b in itertools.pairwise(dims))
        self.act = resolve_nn_activation(activation)
        if hasattr(self.act, "inplace"):  # on each layer's fresh output: saves a copy
            self.act.inplace = True

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        lead = x.shape[:-1]
        x = x.reshape(-1, x.shape[-1])  # one shared input for every MLP's first layer
        for layer in self.layers[:-1]:
            x = self.act(layer(x))
        x = self.layers[-1](x)
        return x.view(x.shape[0], *lead, x.shape[-1])

    def member(self, k: int, x: torch.Tensor) -> torch.Tensor:
        """MLP k alone: [M, in] -> [M, out]."""
        for i, layer in enumerate(self.layers):
            x = torch.addmm(layer.bias[k], x, layer.weight[k])
            if i < len(self.layers) - 1:
                x = self.act(x)
        return x
