"""Batched rotation helpers (numpy). Quaternions are MuJoCo's (w, x, y, z)."""

from __future__ import annotations

import numpy as np


def quat_to_rot(q: np.ndarray) -> np.ndarray:
    """Rotation matrices [N, 3, 3] (body-to-world) from unit quaternions [N, 4]."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    r = np.empty((q.shape[0], 3, 3), dtype=np.float32)
    r[:, 0, 0] = 1 - 2 * (y * y + z * z)
    r[:, 0, 1] = 2 * (x * y - w * z)
    r[:, 0, 2] = 2 * (x * z + w * y)
    r[:, 1, 0] = 2 * (x * y + w * z)
    r[:, 1, 1] = 1 - 2 * (x * x + z * z)
    r[:, 1, 2] = 2 * (y * z - w * x)
    r[:, 2, 0] = 2 * (x * z - w * y)
    r[:, 2, 1] = 2 * (y * z + w * x)
    r[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return r


def yaw_quat(yaw: np.ndarray) -> np.ndarray:
    """Quaternions [N, 4] of pure rotations about z by ``yaw`` (rad)."""
    q = np.zeros((yaw.shape[0], 4))
    q[:, 0] = np.cos(yaw / 2)
    q[:, 3] = np.sin(yaw / 2)
    return q


def yaw_of(rot: np.ndarray) -> np.ndarray:
    """Heading (rad) [N] of body-to-world rotations [N, 3, 3]."""
    return np.arctan2(rot[:, 1, 0], rot[:, 0, 0])


def to_body(rot: np.ndarray, v: np.ndarray) -> np.ndarray:
    """World vectors [N, 3] expressed in the body frame: R^T v."""
    return np.einsum("nji,nj->ni", rot, v)
