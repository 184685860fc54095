"""Run configuration: one pydantic tree for the whole run, loadable from YAML.

Every field has the paper's value (or the usual legged-locomotion convention where the
paper is silent) as its default, so ``RunConfig()`` is the paper's setup. A YAML file
only needs the fields it changes; unknown or invalid fields raise a ``ConfigError`` that
names the field path (e.g. ``env.sim.dt``).
"""

from __future__ import annotations

import functools
import typing
from pathlib import Path
from typing import Annotated, Any

import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    TypeAdapter,
    ValidationError,
    field_validator,
    model_validator,
)

from common.ids import ID_PATTERN
from sim.reward_terms import REWARD_TERMS
from sim.terrains import NUM_LEVELS, TERRAIN_SPECS

# Terrain / task ids, from the terrain registry (sim.terrains.TERRAIN_SPECS). The training
# tasks come first (one critic head each); the evaluation-only terrains follow and never reach
# a critic.
TRAIN_TASKS: tuple[str, ...] = tuple(s.name for s in TERRAIN_SPECS if s.train)
EVAL_TERRAINS: tuple[str, ...] = tuple(s.name for s in TERRAIN_SPECS if not s.train)
TERRAINS: tuple[str, ...] = TRAIN_TASKS + EVAL_TERRAINS
TEACHER, STUDENT = 0, 1


class ConfigError(ValueError):
    """A configuration value is invalid; the message names the field path."""


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True, frozen=False)


Range = tuple[float, float]


def _check_range(v: Range) -> Range:
    if v[0] > v[1]:
        raise ValueError(f"range lower bound {v[0]} exceeds upper bound {v[1]}")
    return v


class SimConfig(_Model):
    dt: float = Field(0.005, gt=0, le=0.05, description="physics step, s")
    decimation: int = Field(4, ge=1, le=50, description="physics steps per policy step")
    episode_length_s: float = Field(20.0, gt=0, description="timeout, s")
    solver_iterations: int = Field(10, ge=1, description="MuJoCo constraint solver iterations")
    solver_ls_iterations: int = Field(20, ge=1, description="MuJoCo line-search iterations")

    @property
    def policy_dt(self) -> float:
        return self.dt * self.decimation


class RobotConfig(_Model):
    kp: float = Field(28.0, gt=0, description="PD stiffness, N*m/rad")
    kd: float = Field(0.65, ge=0, description="PD damping, N*m*s/rad")
    action_scale: float = Field(0.25, gt=0, description="rad per unit action")
    default_pose: tuple[float, ...] = Field(
        (-0.1, 0.8, -1.5, 0.1, 0.8, -1.5, -0.1, 1.0, -1.5, 0.1, 1.0, -1.5),
        description="joint targets for action 0, rad, SDK order FR FL RR RL x (hip, thigh, calf)",
    )
    spawn_height: float = Field(0.32, gt=0, description="base height above terrain at reset, m")
    latency_steps: int = Field(
        0, ge=0, le=20, description="explicit delayed-PD model: action latency, physics steps"
    )
    # passive joint terms beside the PD law (MJCF joint damping, frictionloss, armature)
    joint_damping: tuple[
        Annotated[float, Field(ge=0)], Annotated[float, Field(ge=0)], Annotated[float, Field(ge=0)]
    ] = Field((0.0, 0.0, 0.0), description="passive damping of abduction, hip, knee, N*m*s/rad")
    joint_friction: float = Field(0.0, ge=0, description="dry friction loss per joint, N*m")
    joint_armature: float = Field(0.01, ge=0, description="reflected rotor inertia, kg*m^2")

    @field_validator("default_pose")
    @classmethod
    def _twelve(cls, v: tuple[float, ...]) -> tuple[float, ...]:
        if len(v) != 12:
            raise ValueError(f"default_pose needs 12 joint angles, got {len(v)}")
        return v


class TerrainConfig(_Model):
    tile_size: float = Field(8.0, gt=2, description="sub-terrain side, m")
    platform_size: float = Field(2.0, gt=0, description="start platform side, m")
    horizontal_scale: float = Field(0.02, gt=0, le=0.1, description="height-grid cell, m")
    floor_depth: float = Field(1.0, gt=0, description="depth of gap pits below the surface, m")
    step_height: Range = (0.02, 0.22)
    step_width: float = Field(0.30, gt=0, description="stair tread, m")
    gap_width: Range = (0.05, 0.50)
    obstacle_height: Range = (0.05, 0.50)
    obstacle_spacing: float = Field(2.0, gt=0.5, description="course distance between obstacles, m")
    rough_frequency: Range = Field(
        (18.0, 40.0), description="noise frequency, cycles per 100 m (paper: 18-40)"
    )
    rough_height: Range = Field((0.12, 0.58), description="peak-to-peak height, m")
    rough_cell: float = Field(0.1, gt=0, description="collision height-field cell for rough, m")
    slope_deg: Range = (0.0, 30.0)

    _ranges = field_validator(
        "step_height",
        "gap_width",
        "obstacle_height",
        "rough_frequency",
        "rough_height",
        "slope_deg",
    )(_check_range)

    @model_validator(mode="after")
    def _fits(self) -> TerrainConfig:
        if self.platform_size >= self.tile_size:
            raise ValueError("platform_size must be smaller than tile_size")
        return self


def _check_terrain_ranges() -> None:
    """Every terrain's difficulty names a ``TerrainConfig`` range."""
    for spec in TERRAIN_SPECS:
        if spec.difficulty is not None and spec.difficulty not in TerrainConfig.model_fields:
            raise ValueError(
                f"terrain {spec.name!r}: difficulty {spec.difficulty!r} is not a field of "
                "TerrainConfig"
            )


_check_terrain_ranges()


class CommandConfig(_Model):
    velocity_vx: Range = (-1.0, 1.0)
    velocity_vy: Range = (-0.5, 0.5)
    velocity_wz: Range = (-0.8, 0.8)
    point_vx: Range = (0.0, 1.0)
    heading_stiffness: float = Field(
        0.5, gt=0, description="velocity tasks: w_z = k * heading error (1/s), within velocity_wz"
    )
    resample_interval_s: float = Field(10.0, gt=0, description="command resampling interval, s")
    waypoint_radius: float = Field(0.2, gt=0, description="waypoint counts as reached within, m")

    _ranges = field_validator("velocity_vx", "velocity_vy", "velocity_wz", "point_vx")(_check_range)


class ObsNoiseConfig(_Model):
    """Uniform noise U(-s, s) added to each observation component (units of the raw value)."""

    enabled: bool = False
    ang_vel: float = Field(0.2, ge=0)
    gravity: float = Field(0.05, ge=0)
    dof_pos: float = Field(0.01, ge=0)
    dof_vel: float = Field(1.5, ge=0)
    heightmap: float = Field(0.1, ge=0)
    depth: float = Field(0.0, ge=0, description="Gaussian depth noise std, m")
    depth_dropout: float = Field(0.0, ge=0, le=1, description="probability a pixel reads far")


class DepthConfig(_Model):
    width: int = Field(64, ge=1)
    height: int = Field(48, ge=1)
    hfov_deg: float = Field(87.0, gt=0, lt=180)
    pitch_deg: float = Field(30.0, ge=0, lt=90, description="downward tilt")
    position: tuple[float, float, float] = Field(
        (0.27, 0.0, 0.03), description="camera position in the base frame, m"
    )
    near: float = Field(0.05, ge=0)
    far: float = Field(2.0, gt=0)
    update_interval: int = Field(5, ge=1, description="policy steps between depth updates")

    @model_validator(mode="after")
    def _clip(self) -> DepthConfig:
        if self.near >= self.far:
            raise ValueError("depth near must be smaller than far")
        return self


class ObservationConfig(_Model):
    history_length: int = Field(10, ge=1, description="H, proprioceptive steps in the history")
    ang_vel_scale: float = 0.25
    dof_pos_scale: float = 1.0
    dof_vel_scale: float = 0.05
    heightmap_offset: float = Field(0.5, description="m subtracted from base height")
    heightmap_scale: float = 5.0
    heightmap_clip: float = Field(1.0, gt=0)
    depth: DepthConfig = DepthConfig()
    noise_teacher: ObsNoiseConfig = ObsNoiseConfig()
    noise_student: ObsNoiseConfig = ObsNoiseConfig()


class RewardTermConfig(_Model):
    """One row of the reward table."""

    weights: tuple[float | None, ...] = Field(
        description="signed weight per training task (TRAIN_TASKS order); None = unused"
    )
    params: dict[str, float] = Field(
        default_factory=dict, description="the term function's keyword parameters"
    )


@functools.cache
def _parameter_type(term: str, param: str) -> TypeAdapter:
    """The annotated type of a reward function's parameter (its range)."""
    hints = typing.get_type_hints(REWARD_TERMS[term].func, include_extras=True)
    return TypeAdapter(hints[param])


def _paper_terms() -> dict[str, RewardTermConfig]:
    return {
        name: RewardTermConfig(weights=t.weights, params=dict(t.params))
        for name, t in REWARD_TERMS.items()
    }


# The layout before the term registry: a ``weights`` table and four term parameters, read
# as the same ``terms`` (checkpoints and run folders written then still load).
_EARLIER_PARAMS = {
    "tracking_sigma": (("lin_vel_xy", "ang_vel_z"), "sigma"),
    "base_height_target": (("base_height",), "target"),
    "soft_joint_limit": (("joint_limits",), "soft_fraction"),
    "contact_force_threshold": (("collision",), "threshold"),
}


def _from_earlier_layout(data: dict[str, Any]) -> dict[str, Any]:
    data = dict(data)
    terms, weights = data.get("terms") or {}, data.pop("weights", None) or {}
    if not isinstance(weights, dict) or not isinstance(terms, dict):
        raise ValueError("weights and terms must map term names to their entries")
    if not all(isinstance(t, dict) for t in terms.values()):
        raise ValueError("each reward term must be a mapping (weights, params)")
    terms = {name: dict(term) for name, term in terms.items()}
    for name, row in weights.items():
        terms.setdefault(name, {})["weights"] = row
    for name, term in terms.items():
        if name in REWARD_TERMS and "params" not in term:
            term["params"] = dict(REWARD_TERMS[name].params)
    for key, (names, param) in _EARLIER_PARAMS.items():
        if key in data:
            value = data.pop(key)
            for name in names:
                if name in terms:
                    terms[name]["params"] = {**terms[name]["params"], param: value}
    data["terms"] = terms
    return data


class RewardConfig(_Model):
    terms: dict[str, RewardTermConfig] = Field(
        default_factory=_paper_terms,
        description="the reward table: term -> weights and parameters (defaults: the paper's "
        "table, sim.reward_terms.REWARD_TERMS); a file that sets one entry keeps the others",
    )
    shared_reward: bool = Field(False, description="every task uses the Flat column (ablation)")
    scale_by_dt: bool = Field(True, description="multiply weights by the policy dt")
    only_positive_rewards: bool = Field(
        True,
        description="clip each step's summed reward at 0, termination penalty outside the clip",
    )

    @model_validator(mode="before")
    @classmethod
    def _earlier(cls, data: Any) -> Any:
        if isinstance(data, dict) and ({"weights", *_EARLIER_PARAMS} & data.keys()):
            return _from_earlier_layout(data)
        return data

    @field_validator("terms")
    @classmethod
    def _table(cls, v: dict[str, RewardTermConfig]) -> dict[str, RewardTermConfig]:
        for name, term in v.items():
            known = REWARD_TERMS.get(name)
            if known is None:
                raise ValueError(f"unknown reward term {name!r}; known: {sorted(REWARD_TERMS)}")
            if len(term.weights) != len(TRAIN_TASKS):
                n = len(TRAIN_TASKS)
                raise ValueError(f"term {name!r} needs {n} weights, got {len(term.weights)}")
            unknown = set(term.params) - set(known.params)
            if unknown:
                raise ValueError(
                    f"term {name!r} takes parameters {sorted(known.params)}, got {sorted(unknown)}"
                )
            for param, value in term.params.items():
                try:
                    _parameter_type(name, param).validate_python(value)
                except ValidationError as err:
                    msg = err.errors()[0]["msg"]
                    raise ValueError(f"term {name!r} parameter {param!r}: {msg}") from None
        # a parameter a file does not set keeps the registry's default
        return {
            name: term.model_copy(update={"params": {**REWARD_TERMS[name].params, **term.params}})
            for name, term in v.items()
        }


class TerminationConfig(_Model):
    contact_force: float = Field(1.0, ge=0, description="trunk contact above this ends, N")
    leg_contact_ends: bool = Field(
        False,
        description="hip or thigh contact ends an episode too (else only the collision "
        "term penalises it, as legged_gym does)",
    )
    max_tilt_deg: float = Field(60.0, gt=0, le=180)
    fall_depth: float = Field(0.5, gt=0, description="base this far below spawn surface ends, m")


class DomainRandConfig(_Model):
    """Off by default; the paper switches it on for the second training phase."""

    enabled: bool = False
    friction: Range = (0.5, 1.25)
    added_mass: Range = Field((-1.0, 3.0), description="kg on the trunk")
    com_offset: Range = Field((-0.03, 0.03), description="m, each axis")
    kp_scale: Range = (0.9, 1.1)
    kd_scale: Range = (0.9, 1.1)
    motor_strength: Range = (0.9, 1.1)
    latency_steps: tuple[int, int] = Field((0, 4), description="physics steps")
    push_interval_s: float = Field(8.0, gt=0)
    push_velocity: float = Field(0.5, ge=0, description="max added base xy velocity, m/s")

    _ranges = field_validator(
        "friction", "added_mass", "com_offset", "kp_scale", "kd_scale", "motor_strength"
    )(_check_range)

    @field_validator("latency_steps")
    @classmethod
    def _latency(cls, v: tuple[int, int]) -> tuple[int, int]:
        if not 0 <= v[0] <= v[1] <= 20:
            raise ValueError(f"latency_steps needs 0 <= low <= high <= 20, got {v}")
        return v


class EnvConfig(_Model):
    num_envs: int = Field(64, ge=1, le=4096)
    sim: SimConfig = SimConfig()
    robot: RobotConfig = RobotConfig()
    terrain: TerrainConfig = TerrainConfig()
    commands: CommandConfig = CommandConfig()
    observations: ObservationConfig = ObservationConfig()
    rewards: RewardConfig = RewardConfig()
    termination: TerminationConfig = TerminationConfig()
    domain_rand: DomainRandConfig = DomainRandConfig()


Hidden = tuple[int, ...]


class PolicyConfig(_Model):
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


class AlgorithmConfig(_Model):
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


class TrainerConfig(_Model):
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


class ClusterConfig(_Model):
    """The distributed services: transport, message limits, batching, state files, metrics."""

    router: str = Field(
        "tls/127.0.0.1:7447",
        description="Zenoh endpoint of the router (tls/...; tcp/... for --insecure services)",
    )
    max_message_bytes: int = Field(64 * 2**20, ge=1024, description="larger messages drop")
    learner_batch_env_steps: int = Field(
        1536, ge=1, description="env-steps (T x envs over chunks) per learner iteration"
    )
    max_policy_lag: int = Field(
        4,
        ge=0,
        description="older chunks (in versions) are dropped; 0: actors wait during updates",
    )
    chunks_ahead: int = Field(
        1,
        ge=1,
        description="chunks an actor may have in flight beyond its share of a batch while "
        "the learner updates (services/actor/pacing.py); with max_policy_lag 0 it is 0",
    )
    learner_queue_bytes: int = Field(
        1 << 30, ge=1 << 20, description="rollout bytes that may wait for the learner"
    )
    max_slots: int = Field(
        8192,
        ge=1,
        le=1 << 16,
        description="the curriculum's slot pool never grows beyond this (the wire limits of "
        "a curriculum state message hold up to 65536 slots)",
    )
    pool_slots: int | None = Field(
        None,
        ge=1,
        le=1 << 16,
        description="the pool's configured layout (None: all of max_slots): a released slot "
        "below it keeps its level for the next actor, one beyond it starts afresh "
        "(common/curriculum_state.py)",
    )
    max_actors: int = Field(
        1024, ge=1, le=4096, description="actor ids that may hold slots at once"
    )
    # Bounds a rollout chunk's values must keep where the env itself bounds nothing (the
    # others follow from the env config: ``common.rollout.rollout_bounds``)
    max_abs_reward: float = Field(
        1e4,
        gt=0,
        description="per-step reward; a chunk beyond it drops (returns then stay within "
        "POPArt's sigma range, 1e6, at gamma 0.99)",
    )
    max_abs_policy_output: float = Field(
        1e4,
        gt=0,
        description="action means, sampled actions (action units; the env clips at 100) and "
        "student latents; a chunk beyond it drops",
    )
    min_log_prob: float = Field(
        -1e4, lt=0, description="behaviour log-prob of an action; a chunk below it drops"
    )
    max_contact_force: float = Field(
        1e6,
        gt=0,
        description="foot contact force in the privileged observation, N; a chunk beyond it drops",
    )
    curriculum_state: str = Field("curriculum_state.json", description="under the run folder")
    drop_log_s: float = Field(60.0, gt=0, description="a drop reason is logged this often")
    metrics_port_learner: int = Field(9100, ge=0, le=65535, description="0: no endpoint")
    metrics_port_curriculum: int = Field(9101, ge=0, le=65535)
    metrics_port_actor: int = Field(9102, ge=0, le=65535, description="first actor's port")

    @model_validator(mode="after")
    def _layout_fits_pool(self) -> ClusterConfig:
        if self.pool_slots is not None and self.pool_slots > self.max_slots:
            raise ValueError(f"pool_slots {self.pool_slots} exceeds max_slots {self.max_slots}")
        return self

    @model_validator(mode="after")
    def _window_fits_lag(self) -> ClusterConfig:
        # an actor whose share is one chunk has its chunks used chunks_ahead versions old
        if 0 < self.max_policy_lag < self.chunks_ahead:
            raise ValueError(
                f"chunks_ahead {self.chunks_ahead} exceeds max_policy_lag "
                f"{self.max_policy_lag}: an actor with a share of one chunk would send chunks "
                "that arrive stale"
            )
        return self


class RunConfig(_Model):
    name: str = Field("cts-moe", pattern=ID_PATTERN)
    seed: int = 0
    student_fraction: float = Field(0.15, ge=0, le=1, description="share of student-group envs")
    env: EnvConfig = EnvConfig()
    policy: PolicyConfig = PolicyConfig()
    algorithm: AlgorithmConfig = AlgorithmConfig()
    trainer: TrainerConfig = TrainerConfig()
    cluster: ClusterConfig = ClusterConfig()


def _deep_merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """``over`` on top of ``base``, mapping by mapping (the reward table term by term: a
    file that sets one term's weights keeps that term's parameters and every other term)."""
    out = dict(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _deep_merge(out[key], value)
        else:
            out[key] = value
    return out


def _format_errors(err: ValidationError) -> str:
    lines = []
    for e in err.errors():
        path = ".".join(str(p) for p in e["loc"]) or "<root>"
        got = repr(e.get("input"))
        got = got if len(got) <= 120 else got[:117] + "..."
        lines.append(f"{path}: {e['msg']} (got {got})")
    return "invalid configuration:\n  " + "\n  ".join(lines)


def make_config(overrides: dict[str, Any] | None = None) -> RunConfig:
    """Build a ``RunConfig`` from the defaults plus nested ``overrides``."""
    data = _deep_merge(RunConfig().model_dump(), overrides or {})
    try:
        return RunConfig.model_validate(data)
    except ValidationError as err:
        raise ConfigError(_format_errors(err)) from None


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
