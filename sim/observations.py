"""Observation terms (the paper's observation table) as small pure functions.

Shapes are the contract the learner relies on:
proprio o^p [N, 45], proprio history [N, H, 45] (oldest first), depth [N, 48, 64]
(student envs only; zeros elsewhere), heightmap h [N, 187], task id c [N] (int64),
privileged e [N, 56]. Every float array is float32.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from sim.config import ObservationConfig, ObsNoiseConfig
from sim.obs_spec import PROPRIO_DIM

# 17 x 11 scan points in the yaw-aligned base frame, x-major order (x -0.8..0.8, y -0.5..0.5).
_XS = np.linspace(-0.8, 0.8, 17)
_YS = np.linspace(-0.5, 0.5, 11)
HEIGHT_SCAN_POINTS = (
    np.stack(np.meshgrid(_XS, _YS, indexing="ij"), axis=-1).reshape(-1, 2).astype(np.float32)
)


@dataclass
class Observations:
    """One step's observations for N envs."""

    proprio: np.ndarray  # [N, 45]
    proprio_history: np.ndarray  # [N, H, 45], oldest first, last row = proprio
    depth: np.ndarray  # [N, 48, 64] normalised to [-0.5, 0.5]; zeros for teacher envs
    heightmap: np.ndarray  # [N, 187]
    task_id: np.ndarray  # [N] int64, ids into TERRAINS
    privileged: np.ndarray  # [N, 56]
    group: np.ndarray  # [N] int8, 0 teacher / 1 student

    def as_dict(self) -> dict[str, np.ndarray]:
        return asdict(self)


def proprio(
    commands: np.ndarray,
    ang_vel: np.ndarray,
    gravity: np.ndarray,
    dof_pos_rel: np.ndarray,
    dof_vel: np.ndarray,
    last_actions: np.ndarray,
    cfg: ObservationConfig,
) -> np.ndarray:
    """o^p [N, 45]: command v_xy (2), w_z (1), ang vel (3), gravity (3), q - q0, qdot, a_{t-1}."""
    return np.concatenate(
        [
            commands,
            ang_vel * cfg.ang_vel_scale,
            gravity,
            dof_pos_rel * cfg.dof_pos_scale,
            dof_vel * cfg.dof_vel_scale,
            last_actions,
        ],
        axis=1,
        dtype=np.float32,
    )


def scan_points_world(base_pos: np.ndarray, yaw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World x, y [N, 187] of the heightmap scan points, rotated by base yaw."""
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    px, py = HEIGHT_SCAN_POINTS[:, 0], HEIGHT_SCAN_POINTS[:, 1]
    x = base_pos[:, 0:1] + c * px - s * py
    y = base_pos[:, 1:2] + s * px + c * py
    return x, y


def heightmap(base_z: np.ndarray, terrain_h: np.ndarray, cfg: ObservationConfig) -> np.ndarray:
    """h [N, 187] = clip(z_base - offset - h_terrain, -clip, clip) * scale."""
    rel = base_z[:, None] - cfg.heightmap_offset - terrain_h
    return (np.clip(rel, -cfg.heightmap_clip, cfg.heightmap_clip) * cfg.heightmap_scale).astype(
        np.float32
    )


def privileged(
    lin_vel: np.ndarray,
    foot_force: np.ndarray,
    torques: np.ndarray,
    dof_acc: np.ndarray,
    mass: np.ndarray,
    kp: np.ndarray,
    kd: np.ndarray,
) -> np.ndarray:
    """e [N, 56]: base lin vel (3, m/s), foot contact force norms (4, N), torques (12, N*m),
    joint acc (12, rad/s^2), robot mass (1, kg), joint stiffness Kp (12), joint damping Kd (12)."""
    return np.concatenate(
        [lin_vel, np.linalg.norm(foot_force, axis=2), torques, dof_acc, mass[:, None], kp, kd],
        axis=1,
        dtype=np.float32,
    )


def proprio_noise_scale(noise: ObsNoiseConfig, cfg: ObservationConfig) -> np.ndarray:
    """Per-component uniform noise half-width [45] in observation units (0 where none)."""
    if not noise.enabled:
        return np.zeros(PROPRIO_DIM, np.float32)
    return np.concatenate(
        [
            np.zeros(3),
            np.full(3, noise.ang_vel * cfg.ang_vel_scale),
            np.full(3, noise.gravity),
            np.full(12, noise.dof_pos * cfg.dof_pos_scale),
            np.full(12, noise.dof_vel * cfg.dof_vel_scale),
            np.zeros(12),
        ]
    ).astype(np.float32)
