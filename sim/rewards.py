"""The per-task reward manager, in the style of IsaacLab's manager-based reward.

The terms, their functions, weights and parameters are ``sim.reward_terms``;
``RewardManager`` picks each env's weight column by its task id and sums the weighted terms.
"""

from __future__ import annotations

import functools

import numpy as np

from common.tasks import TERRAINS, TRAIN_TASKS
from sim.config import RewardConfig
from sim.reward_terms import REWARD_TERMS, RewardState

_F32 = np.float32


class RewardManager:
    """Weighted sum of the reward terms, with one weight column per training task.

    ``weights`` is ``[len(TRAIN_TASKS), len(term_names)]``, from ``RewardConfig.terms``
    (``sim.reward_terms.REWARD_TERMS`` by default); "--" entries (None) and terms missing
    from the config are 0. With ``shared_reward`` every task uses the Flat row; with
    ``scale_by_dt`` every weight is multiplied by ``policy_dt`` (s). Terms whose weight is 0
    for every task are not computed and do not appear in ``term_names``. Evaluation terrains
    (ids >= len(TRAIN_TASKS)) use the Flat row. With ``only_positive_rewards`` (legged_gym's
    remedy) the sum of every term but ``termination`` is clipped at 0 each step and the
    termination penalty is added after the clip, so that ending an episode early never
    beats living through it; the per-term contributions are reported unclipped.
    """

    def __init__(self, cfg: RewardConfig, policy_dt: float) -> None:
        if policy_dt <= 0:
            raise ValueError(f"policy_dt must be positive, got {policy_dt}")
        self.cfg = cfg
        n_tasks = len(TRAIN_TASKS)
        full = np.zeros((n_tasks, len(REWARD_TERMS)), dtype=np.float64)
        for j, name in enumerate(REWARD_TERMS):
            term = cfg.terms.get(name)
            if term is not None:
                full[:, j] = [
                    0.0 if term.weights[t] is None else term.weights[t] for t in TRAIN_TASKS
                ]
        if cfg.shared_reward:
            full[:] = full[TRAIN_TASKS.index("flat")]
        if cfg.scale_by_dt:
            full *= policy_dt
        active = np.flatnonzero(np.any(full != 0.0, axis=0))
        names = list(REWARD_TERMS)
        self._names: tuple[str, ...] = tuple(names[j] for j in active)
        self._terms = tuple(
            functools.partial(REWARD_TERMS[n].func, **cfg.terms[n].params) for n in self._names
        )
        self._W = full[:, active].astype(_F32)
        # One row per terrain id: training tasks use their own row, evaluation terrains Flat.
        flat = self._W[TRAIN_TASKS.index("flat")]
        extra = np.repeat(flat[None], len(TERRAINS) - n_tasks, axis=0)
        self._W_terrain = np.concatenate([self._W, extra], axis=0)

    @property
    def term_names(self) -> tuple[str, ...]:
        """Names of the computed terms, in table order (columns of ``weights``)."""
        return self._names

    def tracking_fraction(self, task: int, returns: dict[str, float], length: int) -> float:
        """An episode's tracking return as a fraction of its maximum (weight x ``length``
        steps): the ``lin_vel_xy`` term, or ``waypoint`` where the task weighs it more (the
        point-tracking tasks); 1 = perfect tracking, NaN when the task weighs neither or the
        episode has no steps. ``returns`` are the episode's weighted returns per term."""
        row = self._W_terrain[task]
        best, weight = None, 0.0
        for name in ("lin_vel_xy", "waypoint"):
            if name in self._names and row[self._names.index(name)] > weight:
                best, weight = name, float(row[self._names.index(name)])
        if best is None or length <= 0:
            return float("nan")
        return returns.get(best, 0.0) / (weight * length)

    @property
    def weights(self) -> np.ndarray:
        """Copy of the weight matrix ``[len(TRAIN_TASKS), len(term_names)]`` float32."""
        return self._W.copy()

    def compute(
        self, state: RewardState, task_ids: np.ndarray
    ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Total reward ``[N]`` float32 and each term's weighted contribution ``[N]``.

        ``task_ids`` ``[N]`` int are terrain ids into ``TERRAINS``.
        """
        ids = np.asarray(task_ids)
        if ids.ndim != 1 or not np.issubdtype(ids.dtype, np.integer):
            raise ValueError(
                f"task_ids must be a 1-D integer array, got shape {ids.shape} dtype {ids.dtype}"
            )
        if ids.size and (ids.min() < 0 or ids.max() >= len(TERRAINS)):
            bad = np.unique(ids[(ids < 0) | (ids >= len(TERRAINS))])
            raise ValueError(
                f"task ids {bad.tolist()} outside 0..{len(TERRAINS) - 1} (terrains {TERRAINS})"
            )
        w = self._W_terrain[ids]  # [N, T]
        total = np.zeros(ids.shape[0], dtype=_F32)
        parts: dict[str, np.ndarray] = {}
        for j, (name, term) in enumerate(zip(self._names, self._terms, strict=True)):
            c = w[:, j] * term(state)
            parts[name] = c
            if name != "termination":
                total += c
        if self.cfg.only_positive_rewards:
            total = np.maximum(total, _F32(0.0))
        if "termination" in parts:
            total += parts["termination"]
        return total, parts
