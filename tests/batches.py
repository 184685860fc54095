"""Synthetic rollout batches and small configs for the learner tests."""

from __future__ import annotations

import torch

from common.tasks import TRAIN_TASKS
from cts.config import RunConfig, make_config
from cts.storage.rollout import RolloutBatch

SMALL_POLICY = {
    "privileged_hidden": [32, 32],
    "heightmap_hidden": [32, 32],
    "history_hidden": [32, 32],
    "router_hidden": [32, 32],
    "expert_hidden": [32, 32],
    "critic_hidden": [32, 32],
    "depth_channels": [4, 8, 8],
    "depth_out": 16,
    "gru_hidden": 16,
}


def small_config(**overrides: dict) -> RunConfig:
    """Tiny networks (fast on CPU), the paper's algorithm settings."""
    data: dict = {"policy": dict(SMALL_POLICY)}
    for key, value in overrides.items():
        data[key] = {**data.get(key, {}), **value}
    return make_config(data)


def random_batch(
    cfg: RunConfig,
    t: int = 8,
    n: int = 12,
    s: int = 3,
    seed: int = 0,
    tasks: int = len(TRAIN_TASKS),
) -> RolloutBatch:
    """A valid batch of random data: T steps, N envs, the first S of them students, task
    of env j = j mod ``tasks`` (default: every training task), about one episode end in ten
    steps."""
    g = torch.Generator().manual_seed(seed)
    h = cfg.env.observations.history_length
    d = cfg.env.observations.depth

    def rand(*shape: int) -> torch.Tensor:
        return torch.randn(*shape, generator=g)

    dones = torch.rand(t, n, generator=g) < 0.1
    ids = torch.arange(s)
    student = torch.zeros(t, n, dtype=torch.bool)
    student[:, ids] = True
    return RolloutBatch(
        proprio=rand(t + 1, n, 45),
        privileged=rand(t + 1, n, 56),
        heightmap=rand(t + 1, n, 187).clamp(-5, 5),  # the default heightmap bound
        task=(torch.arange(n) % tasks).expand(t + 1, n).clone(),
        student=student,
        actions=rand(t, n, 12),
        log_prob=rand(t, n) - 12.0,
        action_mean=rand(t, n, 12) * 0.1,
        action_std=torch.ones(t, n, 12),
        rewards=rand(t, n).abs() * 0.1,  # clipped at 0 per step, as the env does
        dones=dones,
        timeouts=dones & (torch.rand(t, n, generator=g) < 0.5),
        student_ids=ids,
        history=rand(t, s, h, 45),
        depth=torch.rand(t, s, d.height, d.width, generator=g) - 0.5,
        student_latent=rand(t, s, cfg.policy.latent_dim),
        hidden0=torch.zeros(s, cfg.policy.gru_hidden),
    )
