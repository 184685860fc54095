"""CTS-MoE policy: teacher and student encoders, router and experts (the paper's network table).

    z_t = psi_t(s) = LN(Linear(MLP(e) (+) MLP(h) (+) onehot(c)))          teacher latent
    z_s = psi_s(o) = LN(Linear(MLP(o^p_{t-H:t}) (+) GRU(CNN(d) (+) o^p)))   student latent
    g   = softmax(router(z))                                              routing weights [E]
    mu  = sum_e g_e * expert_e(z (+) o^p)                                 action mean [12]
    pi(a | z, o^p) = N(mu, diag(std^2)), std learned and state-independent

Teacher-group envs act through z_t, student-group envs through z_s; at deployment only the
student path (``DeployedStudent``) runs. Shapes: B envs, H history steps, proprio 45,
privileged 56, heightmap 187, depth [48, 64] normalised to [-0.5, 0.5], E experts.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import torch
from rsl_rl.modules import CNN, MLP, EmpiricalNormalization, GaussianDistribution
from rsl_rl.utils import resolve_nn_activation
from torch import nn
from torch.nn import functional as F  # noqa: N812

from common.tasks import TRAIN_TASKS
from cts.config import PolicyConfig
from cts.modules.batched_mlp import BatchedMLP
from sim.config import EnvConfig
from sim.obs_spec import HEIGHTMAP_DIM, NUM_ACTIONS, PRIVILEGED_DIM, PROPRIO_DIM

NUM_TASKS = len(TRAIN_TASKS)


class TeacherEncoder(nn.Module):
    """psi_t: (e [B, 56], h [B, 187], task [B] int64) -> z_t [B, latent]. Task ids outside the
    training tasks (the evaluation terrains) are read as flat (task 0), a one-hot the teacher
    has seen."""

    def __init__(self, cfg: PolicyConfig) -> None:
        super().__init__()
        act = cfg.activation
        self.privileged = MLP(PRIVILEGED_DIM, cfg.privileged_out, cfg.privileged_hidden, act)
        self.heightmap = MLP(HEIGHTMAP_DIM, cfg.heightmap_out, cfg.heightmap_hidden, act)
        width = cfg.privileged_out + cfg.heightmap_out + NUM_TASKS
        self.out = nn.Sequential(nn.Linear(width, cfg.latent_dim), nn.LayerNorm(cfg.latent_dim))

    def forward(self, e: torch.Tensor, h: torch.Tensor, task: torch.Tensor) -> torch.Tensor:
        known = (task >= 0) & (task < NUM_TASKS)
        onehot = F.one_hot(torch.where(known, task, 0), NUM_TASKS).to(e.dtype)
        return self.out(torch.cat([self.privileged(e), self.heightmap(h), onehot], dim=-1))


class StudentEncoder(nn.Module):
    """psi_s: (o^p history [B, H, 45], depth [B, 48, 64], o^p [B, 45], GRU state [B, G]) ->
    (z_s [B, latent], new GRU state [B, G]). ``blind`` drops the depth branch: the GRU then
    runs over o^p alone. The GRU is a plain ``nn.GRU`` with its state passed explicitly, so
    the same module unrolls sequences in training and exports to ONNX for deployment."""

    def __init__(self, cfg: PolicyConfig, env: EnvConfig) -> None:
        super().__init__()
        act = cfg.activation
        history = env.observations.history_length
        self.history = MLP(history * PROPRIO_DIM, cfg.history_out, cfg.history_hidden, act)
        self.blind = cfg.blind
        gru_in = PROPRIO_DIM
        if not cfg.blind:
            d = env.observations.depth
            cnn = CNN((d.height, d.width), 1, list(cfg.depth_channels), 3, stride=2, activation=act)
            self.depth = nn.Sequential(
                cnn, nn.Linear(cnn.output_dim, cfg.depth_out), resolve_nn_activation(act)
            )
            gru_in += cfg.depth_out
        self.gru = nn.GRU(gru_in, cfg.gru_hidden)
        width = cfg.gru_hidden + cfg.history_out
        self.out = nn.Sequential(nn.Linear(width, cfg.latent_dim), nn.LayerNorm(cfg.latent_dim))

    def forward(
        self,
        history: torch.Tensor,
        depth: torch.Tensor,
        proprio: torch.Tensor,
        hidden: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        x = proprio if self.blind else torch.cat([self.depth(depth.unsqueeze(1)), proprio], -1)
        out, new_hidden = self.gru(x.unsqueeze(0), hidden.unsqueeze(0).contiguous())
        z = self.out(torch.cat([out[0], self.history(history.flatten(1))], dim=-1))
        return z, new_hidden[0]

    def unroll(
        self,
        history: torch.Tensor,
        depth: torch.Tensor,
        proprio: torch.Tensor,
        hidden: torch.Tensor,
        dones: torch.Tensor,
    ) -> torch.Tensor:
        """z_s [T, B, latent] over sequences [T, B, ...] from the GRU state ``hidden`` [B, G]
        at their start; the state is zeroed after a step whose ``dones`` [T, B] is set."""
        t, b = proprio.shape[:2]
        flat_hist = history.flatten(2).flatten(0, 1)
        hist = self.history(flat_hist).view(t, b, -1)  # all steps at once
        if self.blind:
            x = proprio
        else:
            feat = self.depth(depth.flatten(0, 1).unsqueeze(1)).view(t, b, -1)
            x = torch.cat([feat, proprio], dim=-1)
        outs = []
        h = hidden.unsqueeze(0).contiguous()
        for k in range(t):
            out, h = self.gru(x[k : k + 1], h)
            outs.append(out[0])
            h = h * (1.0 - dones[k].to(h.dtype)).view(1, b, 1)
        return self.out(torch.cat([torch.stack(outs), hist], dim=-1))


class MoEActor(nn.Module):
    """Router and experts: (z [*B, latent], o^p [*B, 45]) -> (mean [*B, 12], router logits
    [*B, E], expert means [E, *B, 12]). The E experts run as one batched MLP."""

    def __init__(self, cfg: PolicyConfig) -> None:
        super().__init__()
        act = cfg.activation
        self.router = MLP(cfg.latent_dim, cfg.num_experts, cfg.router_hidden, act)
        self.experts = BatchedMLP(
            cfg.num_experts, cfg.latent_dim + PROPRIO_DIM, cfg.expert_hidden, NUM_ACTIONS, act
        )

    def forward(
        self, z: torch.Tensor, proprio: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        logits = self.router(z)
        means = self.experts(torch.cat([z, proprio], dim=-1))  # [E, *B, 12]
        g = torch.softmax(logits, dim=-1).movedim(-1, 0).unsqueeze(-1)  # [E, *B, 1]
        return (g * means).sum(0), logits, means


class ObservationArrays(Protocol):
    """One step's observations of B envs as float32 numpy arrays (``sim.observations``)."""

    proprio: np.ndarray  # [B, 45]
    proprio_history: np.ndarray  # [B, H, 45]
    depth: np.ndarray  # [B, 48, 64]
    heightmap: np.ndarray  # [B, 187]
    task_id: np.ndarray  # [B] int64
    privileged: np.ndarray  # [B, 56]


@dataclass
class PolicyStep:
    """One act step of B envs, S of them acting as students (rows ``students``)."""

    proprio: torch.Tensor  # [B, 45], raw
    privileged: torch.Tensor  # [B, 56], raw
    heightmap: torch.Tensor  # [B, 187], raw
    task: torch.Tensor  # [B] int64
    history: torch.Tensor  # [S, H, 45], raw, the student rows'
    depth: torch.Tensor  # [S, 48, 64], the student rows'
    student_latent: torch.Tensor  # [S, latent], z_s
    hidden: torch.Tensor  # [S, G], the student rows' GRU state after this step
    mean: torch.Tensor  # [B, 12], action mean
    logits: torch.Tensor  # [B, E], router logits
    experts: torch.Tensor  # [E, B, 12], expert means


class CTSPolicy(nn.Module):
    """Everything an actor needs to act: observation normalisers, both encoders, the MoE
    actor and the action distribution (state-independent std)."""

    def __init__(self, cfg: PolicyConfig, env: EnvConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.proprio_norm = EmpiricalNormalization(PROPRIO_DIM)
        self.privileged_norm = EmpiricalNormalization(PRIVILEGED_DIM)
        self.heightmap_norm = EmpiricalNormalization(HEIGHTMAP_DIM)
        self.teacher = TeacherEncoder(cfg)
        self.student = StudentEncoder(cfg, env)
        self.actor = MoEActor(cfg)
        self.distribution = GaussianDistribution(NUM_ACTIONS, init_std=cfg.init_std)

    # ------------------------------------------------------------------ encoders
    def teacher_latent(
        self, privileged: torch.Tensor, heightmap: torch.Tensor, task: torch.Tensor
    ) -> torch.Tensor:
        """z_t [B, latent] from raw privileged e [B, 56], heightmap [B, 187], task [B]."""
        e = self.privileged_norm(privileged)
        return self.teacher(e, self.heightmap_norm(heightmap), task)

    def student_latent(
        self,
        history: torch.Tensor,
        depth: torch.Tensor,
        proprio: torch.Tensor,
        hidden: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(z_s [B, latent], GRU state [B, G]) from raw history, depth, proprio, state."""
        p = self.proprio_norm
        return self.student(p(history), depth, p(proprio), hidden)

    def student_sequence(
        self,
        history: torch.Tensor,
        depth: torch.Tensor,
        proprio: torch.Tensor,
        hidden: torch.Tensor,
        dones: torch.Tensor,
    ) -> torch.Tensor:
        """z_s [T, B, latent] over raw sequences [T, B, ...] (see ``StudentEncoder.unroll``)."""
        p = self.proprio_norm
        return self.student.unroll(p(history), depth, p(proprio), hidden, dones)

    def initial_hidden(self, batch: int, device: torch.device | str = "cpu") -> torch.Tensor:
        """Zero GRU state [batch, G]."""
        return torch.zeros(batch, self.cfg.gru_hidden, device=device)

    # ------------------------------------------------------------------ actor
    def action_mean(
        self, z: torch.Tensor, proprio: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(mean [B, 12], router logits [B, E], expert means [E, B, 12]) from z and raw o^p."""
        return self.actor(z, self.proprio_norm(proprio))

    def act(self, obs: ObservationArrays, students: np.ndarray, hidden: torch.Tensor) -> PolicyStep:
        """One policy step: rows ``students`` ([S] int) act through z_s and their GRU state
        ``hidden`` [S, G], every other row through z_t. The one act path of training
        (the rollout collector samples around ``mean``), evaluation and video."""
        t = functools.partial(torch.as_tensor, device=hidden.device)
        proprio, task = t(obs.proprio), t(obs.task_id)
        privileged, heightmap = t(obs.privileged), t(obs.heightmap)
        sid = t(students)
        history, depth = t(obs.proprio_history[students]), t(obs.depth[students])
        z = proprio.new_empty(proprio.shape[0], self.cfg.latent_dim)
        teachers = np.setdiff1d(np.arange(proprio.shape[0]), students)
        if teachers.size:
            tid = t(teachers)
            z[tid] = self.teacher_latent(privileged[tid], heightmap[tid], task[tid])
        z_s, hidden = self.student_latent(history, depth, proprio[sid], hidden)
        z[sid] = z_s
        mean, logits, experts = self.action_mean(z, proprio)
        return PolicyStep(
            proprio, privileged, heightmap, task, history, depth, z_s, hidden, mean, logits,
            experts,
        )  # fmt: skip

    def update_normalization(
        self, proprio: torch.Tensor, privileged: torch.Tensor, heightmap: torch.Tensor
    ) -> None:
        """Fold a batch of raw observations [*, dim] into the running statistics."""
        self.proprio_norm.update(proprio.reshape(-1, PROPRIO_DIM))
        self.privileged_norm.update(privileged.reshape(-1, PRIVILEGED_DIM))
        self.heightmap_norm.update(heightmap.reshape(-1, HEIGHTMAP_DIM))


class DeployedStudent(nn.Module):
    """The deployable policy: (o^p [B, 45], history [B, H, 45], depth [B, 48, 64], GRU state
    h_in [1, B, G]) -> (action mean [B, 12], h_out [1, B, G]); no privileged input."""

    def __init__(self, policy: CTSPolicy) -> None:
        super().__init__()
        self.proprio_norm = policy.proprio_norm
        self.student = policy.student
        self.actor = policy.actor

    def forward(
        self,
        proprio: torch.Tensor,
        history: torch.Tensor,
        depth: torch.Tensor,
        h_in: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        p = self.proprio_norm(proprio)
        z, h = self.student(self.proprio_norm(history), depth, p, h_in[0])
        mean, _, _ = self.actor(z, p)
        return mean, h.unsqueeze(0)
