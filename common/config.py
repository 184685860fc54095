"""What every part of the run config shares: its model base, ranges, errors and merging, and
the services' own section (``ClusterConfig``).

The run config is one pydantic tree (``cts.config.RunConfig``): the simulator's sections are
declared in ``sim/config.py``, the method's (policy, algorithm, trainer) in
``cts/config.py``, and this module is the part below both. Unknown or invalid fields raise a
``ConfigError`` that names the field path (e.g. ``env.sim.dt``).
"""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator


class ConfigError(ValueError):
    """A configuration value is invalid; the message names the field path."""


class ConfigModel(BaseModel):
    """A config section: unknown fields are errors, assignments are validated."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True, frozen=False)


Range = tuple[float, float]


def check_range(v: Range) -> Range:
    """A (low, high) range whose low does not exceed its high."""
    if v[0] > v[1]:
        raise ValueError(f"range lower bound {v[0]} exceeds upper bound {v[1]}")
    return v


def deep_merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """``over`` on top of ``base``, mapping by mapping (the reward table term by term: a
    file that sets one term's weights keeps that term's parameters and every other term)."""
    out = dict(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = value
    return out


def format_errors(err: ValidationError) -> str:
    lines = []
    for e in err.errors():
        path = ".".join(str(p) for p in e["loc"]) or "<root>"
        got = repr(e.get("input"))
        got = got if len(got) <= 120 else got[:117] + "..."
        lines.append(f"{path}: {e['msg']} (got {got})")
    return "invalid configuration:\n  " + "\n  ".join(lines)


class ClusterConfig(ConfigModel):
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
        "(cts/curriculum_state.py)",
    )
    max_actors: int = Field(
        1024, ge=1, le=4096, description="actor ids that may hold slots at once"
    )
    # Bounds a rollout chunk's values must keep where the env itself bounds nothing (the
    # others follow from the env config: ``cts.storage.rollout.rollout_bounds``)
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
