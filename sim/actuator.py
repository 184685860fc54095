"""Joint-space PD actuator computed in the env, with an optional explicit delay.

target q* = default pose + action * action_scale (set once per policy step);
torque    = strength * (Kp (q* - q) - Kd qdot), clipped to the motor limits
(computed every physics step). With latency k, the target applied at a physics step is the
one commanded k physics steps earlier (per env, randomisable).
"""

from __future__ import annotations

import numpy as np


class DelayedPDActuator:
    """Batched PD over N envs x 12 joints. Gains and limits in SI units."""

    def __init__(self, num_envs: int, torque_limit: np.ndarray, max_latency: int) -> None:
        self.num_envs = num_envs
        self.torque_limit = torque_limit.astype(np.float32)
        self.kp = np.zeros((num_envs, 12), np.float32)
        self.kd = np.zeros((num_envs, 12), np.float32)
        self.strength = np.ones((num_envs, 12), np.float32)
        self.latency = np.zeros(num_envs, np.int64)
        self._depth = max_latency + 1
        self._buf = np.zeros((self._depth, num_envs, 12), np.float32)  # ring of targets
        self._head = 0
        self._target = np.zeros((num_envs, 12), np.float32)
        self._rows = np.arange(num_envs)

    def set_target(self, target: np.ndarray) -> None:
        """Joint targets [N, 12] (rad) for the coming policy step."""
        self._target[:] = target

    def reset(self, ids: np.ndarray, target: np.ndarray) -> None:
        """Fill the delay line of envs ``ids`` with ``target`` [len(ids), 12]."""
        self._buf[:, ids] = target
        self._target[ids] = target

    def torques(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """Torques [N, 12] (N*m) for one physics step; advances the delay line."""
        self._head = (self._head + 1) % self._depth
        self._buf[self._head] = self._target
        slot = (self._head - self.latency) % self._depth
        applied = self._buf[slot, self._rows]
        tau = self.strength * (self.kp * (applied - q) - self.kd * qd)
        return np.clip(tau, -self.torque_limit, self.torque_limit)
