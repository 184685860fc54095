"""Observation and action shapes: the contract between the simulator and the learner."""

from __future__ import annotations

from sim.config import EnvConfig

PROPRIO_DIM = 45  # o^p: command (3), ang vel (3), gravity (3), q - q0 (12), qdot (12), a (12)
HEIGHTMAP_DIM = 187  # h: 17 x 11 scan points
PRIVILEGED_DIM = 56  # e: lin vel (3), contacts (4), torques, joint acc, mass (1), Kp, Kd
NUM_ACTIONS = 12
ACTION_CLIP = 100.0  # the env clips actions to +-this (action units)
RUNAWAY_SPEED = 1e3  # the env resets a robot with any |qvel| above this (m/s, rad/s)


def obs_shapes(cfg: EnvConfig) -> dict[str, tuple[int, ...]]:
    """Per-env shape of every float observation, named as in ``Observations``."""
    d = cfg.observations.depth
    return {
        "proprio": (PROPRIO_DIM,),
        "proprio_history": (cfg.observations.history_length, PROPRIO_DIM),
        "depth": (d.height, d.width),
        "heightmap": (HEIGHTMAP_DIM,),
        "privileged": (PRIVILEGED_DIM,),
    }
