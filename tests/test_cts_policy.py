"""The policy's one act path: teacher rows through z_t, student rows through z_s."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import torch
from batches import small_config

from common.tasks import TERRAINS, TRAIN_TASKS
from cts.modules.cts_policy import CTSPolicy
from sim.obs_spec import HEIGHTMAP_DIM, PRIVILEGED_DIM, PROPRIO_DIM


def observations(cfg, n: int, rng: np.random.Generator) -> SimpleNamespace:
    d, h = cfg.env.observations.depth, cfg.env.observations.history_length
    f = np.float32
    return SimpleNamespace(
        proprio=rng.standard_normal((n, PROPRIO_DIM)).astype(f),
        proprio_history=rng.standard_normal((n, h, PROPRIO_DIM)).astype(f),
        depth=rng.uniform(-0.5, 0.5, (n, d.height, d.width)).astype(f),
        heightmap=rng.standard_normal((n, HEIGHTMAP_DIM)).astype(f),
        task_id=rng.integers(0, len(TRAIN_TASKS), n),
        privileged=rng.standard_normal((n, PRIVILEGED_DIM)).astype(f),
    )


@torch.no_grad()
def test_act_runs_each_row_through_its_groups_encoder() -> None:
    torch.manual_seed(0)
    cfg = small_config()
    policy = CTSPolicy(cfg.policy, cfg.env)
    obs = observations(cfg, 5, np.random.default_rng(0))
    students = np.array([1, 4])
    hidden = torch.randn(2, cfg.policy.gru_hidden)
    a = policy.act(obs, students, hidden)

    t = torch.as_tensor
    teachers = [0, 2, 3]
    z_t = policy.teacher_latent(t(obs.privileged), t(obs.heightmap), t(obs.task_id))[teachers]
    z_s, h = policy.student_latent(
        t(obs.proprio_history[students]), t(obs.depth[students]), t(obs.proprio[students]), hidden
    )
    mean_t, _, _ = policy.action_mean(z_t, t(obs.proprio[teachers]))
    mean_s, _, _ = policy.action_mean(z_s, t(obs.proprio[students]))
    torch.testing.assert_close(a.mean[teachers], mean_t)
    torch.testing.assert_close(a.mean[students], mean_s)
    torch.testing.assert_close(a.student_latent, z_s)
    torch.testing.assert_close(a.hidden, h)
    assert not torch.equal(a.hidden, hidden)
    assert a.logits.shape == (5, cfg.policy.num_experts)
    assert a.experts.shape == (cfg.policy.num_experts, 5, 12)


@torch.no_grad()
def test_an_all_teacher_step_leaves_no_student_rows() -> None:
    cfg = small_config()
    policy = CTSPolicy(cfg.policy, cfg.env)
    obs = observations(cfg, 3, np.random.default_rng(1))
    a = policy.act(obs, np.arange(0), policy.initial_hidden(0))
    assert a.student_latent.shape == (0, cfg.policy.latent_dim)
    assert a.history.shape[0] == 0 and torch.isfinite(a.mean).all()


@torch.no_grad()
def test_the_teacher_reads_an_evaluation_terrain_as_flat() -> None:
    cfg = small_config()
    policy = CTSPolicy(cfg.policy, cfg.env)
    obs = observations(cfg, 2, np.random.default_rng(2))
    obs.task_id = np.array([TERRAINS.index("rough"), TRAIN_TASKS.index("flat")])
    obs.privileged[1], obs.heightmap[1] = obs.privileged[0], obs.heightmap[0]
    obs.proprio[1] = obs.proprio[0]
    a = policy.act(obs, np.arange(0), policy.initial_hidden(0))
    torch.testing.assert_close(a.mean[0], a.mean[1])
    obs.task_id[1] = TRAIN_TASKS.index("gap")
    b = policy.act(obs, np.arange(0), policy.initial_hidden(0))
    assert not torch.allclose(b.mean[0], b.mean[1])
