"""Domain randomisation: the physical parameters an env's next episode runs with, drawn in
one place (``domain_rand`` of the env config; the paper switches it on for its second
training phase). The env applies them to its model and actuator."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim.config import DomainRandConfig, RobotConfig


@dataclass
class PhysicsDraw:
    """Parameters for k envs. Friction, added trunk mass (kg) and centre-of-mass offset (m)
    are None when randomisation is off: the model keeps what it has."""

    kp: np.ndarray  # [k, 12] or the nominal gains
    kd: np.ndarray
    strength: np.ndarray  # motor strength factor
    latency: np.ndarray | int  # physics steps
    friction: np.ndarray | None = None  # [k]
    added_mass: np.ndarray | None = None  # [k]
    com_offset: np.ndarray | None = None  # [k, 3]


def draw(dr: DomainRandConfig, robot: RobotConfig, rng: np.random.Generator, k: int) -> PhysicsDraw:
    """The parameters of k envs: nominal when ``dr`` is off, else sampled from its ranges
    (``rng`` is drawn from in a fixed order: friction, mass, offset, gains, strength,
    latency)."""
    if not dr.enabled:
        return PhysicsDraw(robot.kp, robot.kd, np.float64(1.0), robot.latency_steps)
    friction = rng.uniform(*dr.friction, k)
    added = rng.uniform(*dr.added_mass, k)
    com = rng.uniform(*dr.com_offset, (k, 3))
    kp = robot.kp * rng.uniform(*dr.kp_scale, (k, 12))
    kd = robot.kd * rng.uniform(*dr.kd_scale, (k, 12))
    strength = rng.uniform(*dr.motor_strength, (k, 12))
    latency = rng.integers(dr.latency_steps[0], dr.latency_steps[1] + 1, k)
    return PhysicsDraw(kp, kd, strength, latency, friction, added, com)
