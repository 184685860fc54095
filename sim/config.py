"""The simulator's config: physics, robot, terrain, commands, observations, rewards,
terminations and domain randomisation (``EnvConfig``, the ``env`` section of the run
config, ``cts.config.RunConfig``).

Every field has the paper's value (or the usual legged-locomotion convention where the
paper is silent) as its default. The reward table's defaults and validation come from the
reward registry (``sim.reward_terms.REWARD_TERMS``), each terrain's difficulty from its
``TerrainSpec`` (``sim.terrains``).
"""

from __future__ import annotations

import functools
import typing
from typing import Annotated, Any

from pydantic import Field, TypeAdapter, ValidationError, field_validator, model_validator

from common.config import ConfigModel, Range, check_range
from common.tasks import TRAIN_TASKS
from sim.reward_terms import REWARD_TERMS
from sim.terrains import TERRAIN_SPECS


class SimConfig(ConfigModel):
    dt: float = Field(0.005, gt=0, le=0.05, description="physics step, s")
    decimation: int = Field(4, ge=1, le=50, description="physics steps per policy step")
    episode_length_s: float = Field(20.0, gt=0, description="timeout, s")
    solver_iterations: int = Field(10, ge=1, description="MuJoCo constraint solver iterations")
    solver_ls_iterations: int = Field(20, ge=1, description="MuJoCo line-search iterations")

    @property
    def policy_dt(self) -> float:
        return self.dt * self.decimation


class RobotConfig(ConfigModel):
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


def _difficulties() -> dict[str, Range]:
    return {s.name: s.difficulty for s in TERRAIN_SPECS if s.difficulty is not None}


# The layout before the ranges moved onto the terrain specs: one field per quantity, read
# as the same ranges of the terrains it spans (checkpoints and run folders written then load).
# Where a file gives one, it sets those terrains' ranges: merged onto the defaults, which
# name every terrain, an explicit ``difficulty`` entry cannot be told from a default one.
_EARLIER_RANGES = {
    "step_height": ("ascend", "descend"),
    "gap_width": ("gap",),
    "obstacle_height": ("climb_up", "climb_down"),
    "rough_height": ("rough",),
    "slope_deg": ("slope_up", "slope_down"),
}


class TerrainConfig(ConfigModel):
    tile_size: float = Field(8.0, gt=2, description="sub-terrain side, m")
    platform_size: float = Field(2.0, gt=0, description="start platform side, m")
    horizontal_scale: float = Field(0.02, gt=0, le=0.1, description="height-grid cell, m")
    floor_depth: float = Field(1.0, gt=0, description="depth of gap pits below the surface, m")
    difficulty: dict[str, Range] = Field(
        default_factory=_difficulties,
        description="terrain -> the range its parameter spans from level 0 to the last, in "
        "its builder's unit (defaults: each TerrainSpec's, sim/terrains.py); a terrain left "
        "out keeps its spec's",
    )
    step_width: float = Field(0.30, gt=0, description="stair tread, m")
    obstacle_spacing: float = Field(2.0, gt=0.5, description="course distance between obstacles, m")
    rough_frequency: Range = Field(
        (18.0, 40.0), description="noise frequency, cycles per 100 m (paper: 18-40)"
    )
    rough_cell: float = Field(0.1, gt=0, description="collision height-field cell for rough, m")

    _ranges = field_validator("rough_frequency")(check_range)

    @model_validator(mode="before")
    @classmethod
    def _earlier(cls, data: Any) -> Any:
        if not isinstance(data, dict) or not _EARLIER_RANGES.keys() & data.keys():
            return data
        data = dict(data)
        ranges = dict(data.get("difficulty") or {})
        for key, terrains in _EARLIER_RANGES.items():
            if key in data:
                ranges.update(dict.fromkeys(terrains, data.pop(key)))
        return {**data, "difficulty": ranges}

    @field_validator("difficulty")
    @classmethod
    def _difficulty(cls, v: dict[str, Range]) -> dict[str, Range]:
        known = _difficulties()
        unknown = sorted(set(v) - set(known))
        if unknown:
            raise ValueError(
                f"{unknown} have no difficulty range; terrains that do: {sorted(known)}"
            )
        for name, bounds in v.items():
            try:
                check_range(bounds)
            except ValueError as err:
                raise ValueError(f"{name}: {err}") from None
        return {**known, **v}

    @model_validator(mode="after")
    def _fits(self) -> TerrainConfig:
        if self.platform_size >= self.tile_size:
            raise ValueError("platform_size must be smaller than tile_size")
        return self


class CommandConfig(ConfigModel):
    velocity_vx: Range = (-1.0, 1.0)
    velocity_vy: Range = (-0.5, 0.5)
    velocity_wz: Range = (-0.8, 0.8)
    point_vx: Range = (0.0, 1.0)
    heading_stiffness: float = Field(
        0.5, gt=0, description="velocity tasks: w_z = k * heading error (1/s), within velocity_wz"
    )
    resample_interval_s: float = Field(10.0, gt=0, description="command resampling interval, s")
    waypoint_radius: float = Field(0.2, gt=0, description="waypoint counts as reached within, m")

    _ranges = field_validator("velocity_vx", "velocity_vy", "velocity_wz", "point_vx")(check_range)


class ObsNoiseConfig(ConfigModel):
    """Uniform noise U(-s, s) added to each observation component (units of the raw value)."""

    enabled: bool = False
    ang_vel: float = Field(0.2, ge=0)
    gravity: float = Field(0.05, ge=0)
    dof_pos: float = Field(0.01, ge=0)
    dof_vel: float = Field(1.5, ge=0)
    heightmap: float = Field(0.1, ge=0)
    depth: float = Field(0.0, ge=0, description="Gaussian depth noise std, m")
    depth_dropout: float = Field(0.0, ge=0, le=1, description="probability a pixel reads far")


class DepthConfig(ConfigModel):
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


class ObservationConfig(ConfigModel):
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


class RewardTermConfig(ConfigModel):
    """One row of the reward table: its weight per training task, by task name, and its
    parameters. A task or a parameter left out keeps the registry's (``RewardConfig``); the
    earlier layout's list of weights, one per task in ``TRAIN_TASKS`` order, reads as the
    same row."""

    weights: dict[str, float | None] = Field(
        default_factory=dict, description="training task -> signed weight; None = unused"
    )
    params: dict[str, float] = Field(
        default_factory=dict, description="the term function's keyword parameters"
    )

    @field_validator("weights", mode="before")
    @classmethod
    def _by_name(cls, v: Any) -> Any:
        if isinstance(v, list | tuple):
            if len(v) != len(TRAIN_TASKS):
                raise ValueError(
                    f"a list of weights needs {len(TRAIN_TASKS)}, one per training task "
                    f"{TRAIN_TASKS}, got {len(v)}"
                )
            return dict(zip(TRAIN_TASKS, v, strict=True))
        return v

    @field_validator("weights")
    @classmethod
    def _tasks(cls, v: dict[str, float | None]) -> dict[str, float | None]:
        unknown = sorted(set(v) - set(TRAIN_TASKS))
        if unknown:
            raise ValueError(f"{unknown} are not training tasks {TRAIN_TASKS}")
        return v


@functools.cache
def _parameter_type(term: str, param: str) -> TypeAdapter:
    """The annotated type of a reward function's parameter (its range)."""
    hints = typing.get_type_hints(REWARD_TERMS[term].func, include_extras=True)
    return TypeAdapter(hints[param])


def _paper_terms() -> dict[str, RewardTermConfig]:
    return {
        name: RewardTermConfig(weights=t.per_task(), params=dict(t.params))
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


class RewardConfig(ConfigModel):
    terms: dict[str, RewardTermConfig] = Field(
        default_factory=_paper_terms,
        description="the reward table: term -> weights by task and parameters (defaults: the "
        "paper's table, sim.reward_terms.REWARD_TERMS, which python -m sim.reward_terms "
        "prints); a file that sets one entry keeps the others",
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
        # a task's weight or a parameter that a file does not set keeps the registry's
        return {
            name: RewardTermConfig(
                weights={**REWARD_TERMS[name].per_task(), **term.weights},
                params={**REWARD_TERMS[name].params, **term.params},
            )
            for name, term in v.items()
        }


class TerminationConfig(ConfigModel):
    contact_force: float = Field(1.0, ge=0, description="trunk contact above this ends, N")
    leg_contact_ends: bool = Field(
        False,
        description="hip or thigh contact ends an episode too (else only the collision "
        "term penalises it, as legged_gym does)",
    )
    max_tilt_deg: float = Field(60.0, gt=0, le=180)
    fall_depth: float = Field(0.5, gt=0, description="base this far below spawn surface ends, m")


class DomainRandConfig(ConfigModel):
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
    )(check_range)

    @field_validator("latency_steps")
    @classmethod
    def _latency(cls, v: tuple[int, int]) -> tuple[int, int]:
        if not 0 <= v[0] <= v[1] <= 20:
            raise ValueError(f"latency_steps needs 0 <= low <= high <= 20, got {v}")
        return v


class EnvConfig(ConfigModel):
    num_envs: int = Field(64, ge=1, le=4096)
    sim: SimConfig = SimConfig()
    robot: RobotConfig = RobotConfig()
    terrain: TerrainConfig = TerrainConfig()
    commands: CommandConfig = CommandConfig()
    observations: ObservationConfig = ObservationConfig()
    rewards: RewardConfig = RewardConfig()
    termination: TerminationConfig = TerminationConfig()
    domain_rand: DomainRandConfig = DomainRandConfig()
