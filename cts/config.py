"""The run config: one pydantic tree for the whole run, loadable from YAML.

``RunConfig`` composes the simulator's section (``env``, ``sim/config.py``), the method's
(``policy``, ``algorithm``, ``trainer``, below) and the services' (``cluster``,
``common/config.py``). Every field has the paper's value (or the usual legged-locomotion
convention where the paper is silent) as its default, so ``RunConfig()`` is the paper's
setup. A YAML file only needs the fields it changes; unknown or invalid fields raise a
``ConfigError`` that names the field path (e.g. ``env.sim.dt``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml
from pydantic import Field, ValidationError, field_validator

from common.config import ClusterConfig, ConfigError, ConfigModel, deep_merge, format_errors
from common.ids import ID_PATTERN
from common.tasks import NUM_LEVELS, TRAIN_TASKS
from sim.config import EnvConfig

Hidden = tuple[int, ...]


class PolicyConfig(ConfigModel):
    """The paper's network table: encoders, router, experts and critics."""

    latent_dim: int = Field(32, ge=1, description="z, the teacher and student latent")
    activation: str = "elu"
    # teacher encoder psi_t: MLP(e) (+) MLP(h) (+) one-hot(c) -> Linear + LayerNorm -> z
    privileged_hidden: Hidden = (512, 256)
    privileged_out: int = Field(32, ge=1)
    heightmap_hidden: Hidden = (512, 256)
    heightmap_out: int = Field(128, ge=1)
    # student encoder psi_s: MLP(o^p history) (+) GRU(CNN(d) (+) o^p) -> Linear + LN -> z
    history_hidden: Hidden = (512, 256)
    history_out: int = Field(32, ge=1)
    depth_channels: Hidden = (16, 32, 64)
    depth_out: int = Field(128, ge=1)
    gru_hidden: int = Field(256, ge=1)
    blind: bool = Field(False, description="drop the depth branch (the blind baselines)")
    # actor: router MLP(z) -> E logits; experts MLP(z (+) o^p) -> 12 action means
    router_hidden: Hidden = (512, 256)
    num_experts: int = Field(6, ge=1, description="E; 1 is the CTS-Single baseline")
    expert_hidden: Hidden = (512, 256, 128)
    init_std: float = Field(1.0, gt=0, description="initial action std")
    # critics: MLP(z_teacher (+) o^p) -> 1, one head per task (or one shared)
    critic_hidden: Hidden = (512, 256, 128)
    shared_critic: bool = Field(False, description="one value head for all tasks (ablation)")


class AlgorithmConfig(ConfigModel):
    """The paper's hyperparameter table (PPO, MoE auxiliary losses, distillation)."""

    clip: float = Field(0.2, gt=0)
    learning_rate: float = Field(1e-3, gt=0)
    schedule: str = Field("adaptive", pattern="^(adaptive|fixed)$")
    desired_kl: float = Field(0.01, gt=0)
    gamma: float = Field(0.99, gt=0, le=1)
    lam: float = Field(0.95, ge=0, le=1)
    num_epochs: int = Field(5, ge=1)
    num_mini_batches: int = Field(4, ge=1)
    value_coef: float = Field(1.0, ge=0)
    entropy_coef: float = Field(0.005, ge=0)
    max_grad_norm: float = Field(1.0, gt=0)
    huber_delta: float = Field(1.0, gt=0, description="Huber loss threshold, whitened units")
    popart_beta: float = Field(0.05, gt=0, le=1, description="EMA rate of the return stats")
    router_entropy_coef: float = Field(5e-4, ge=0)
    balance_coef: float = Field(2e-3, ge=0)
    logit_coef: float = Field(1e-5, ge=0)
    behavior_coef: float = Field(1.0, ge=0, description="distillation MSE coefficient")
    distill_learning_rate: float = Field(1e-3, gt=0)
    distill_epochs: int = Field(1, ge=1)
    distill_mini_batches: int = Field(1, ge=1, description="over student envs")


class TrainerConfig(ConfigModel):
    device: str = Field("cpu", description="torch device: cpu, cuda, cuda:1, ...")
    tasks: tuple[str, ...] = Field(TRAIN_TASKS, description="training tasks, cycled over envs")
    max_initial_level: int = Field(0, ge=0, lt=NUM_LEVELS, description="levels drawn 0..this")
    torch_threads: int = Field(0, ge=0, description="0: leave torch's default")
    steps_per_env: int = Field(24, ge=1, description="T, policy steps per rollout")
    iterations: int = Field(1500, ge=1)
    save_interval: int = Field(50, ge=1, description="iterations between checkpoints")
    keep_checkpoints: int = Field(5, ge=1)
    log_dir: str = Field("runs", description="runs are written to log_dir/name")

    @field_validator("tasks")
    @classmethod
    def _tasks(cls, v: tuple[str, ...]) -> tuple[str, ...]:
        unknown = [t for t in v if t not in TRAIN_TASKS]
        if unknown or not v:
            raise ValueError(f"tasks must be training tasks {TRAIN_TASKS}, got {v}")
        return v


class RunConfig(ConfigModel):
    name: str = Field("cts-moe", pattern=ID_PATTERN)
    seed: int = 0
    student_fraction: float = Field(0.15, ge=0, le=1, description="share of student-group envs")
    env: EnvConfig = EnvConfig()
    policy: PolicyConfig = PolicyConfig()
    algorithm: AlgorithmConfig = AlgorithmConfig()
    trainer: TrainerConfig = TrainerConfig()
    cluster: ClusterConfig = ClusterConfig()


def make_config(overrides: dict[str, Any] | None = None) -> RunConfig:
    """Build a ``RunConfig`` from the defaults plus nested ``overrides``."""
    data = deep_merge(RunConfig().model_dump(), overrides or {})
    try:
        return RunConfig.model_validate(data)
    except ValidationError as err:
        raise ConfigError(format_errors(err)) from None


def config_differences(a: RunConfig, b: RunConfig) -> list[str]:
    """Dotted paths of the fields whose values differ between two configs, sorted."""

    def leaves(d: Any, prefix: str) -> dict[str, Any]:
        if not isinstance(d, dict):
            return {prefix: d}
        out: dict[str, Any] = {}
        for k, v in d.items():
            out.update(leaves(v, f"{prefix}.{k}" if prefix else k))
        return out

    la, lb = leaves(a.model_dump(mode="json"), ""), leaves(b.model_dump(mode="json"), "")
    return sorted(k for k in la.keys() | lb.keys() if la.get(k) != lb.get(k))


def load_config(path: str | Path) -> RunConfig:
    """Load a YAML file of overrides on top of the defaults; errors name the field."""
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as err:
        raise ConfigError(f"{path}: not valid YAML: {err}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: top level must be a mapping, got {type(data).__name__}")
    try:
        return make_config(data)
    except ConfigError as err:
        raise ConfigError(f"{path}: {err}") from None
