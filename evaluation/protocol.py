"""The paper's evaluation protocol: the terrain x level x command grid and the tracking error.

Terrains as the paper's tables name them: Flat (F), Ascend (A), Descend (D), Gaps (G),
Climb Up (CU), Climb Down (CD) and the unseen Slope (SL*) and Rough (R*); levels 0-5;
forward commands v_x in {0.5, 0.75, 1.0} m/s with v_y = w_z = 0; 15 episodes per
(terrain, level, command). Slope episodes alternate between the up and the down slope
tile (even episodes up, odd ones down).

Per episode (the paper's Eq. for eta), with I_term = 1 for an early termination:
    eta_k = (1 - I_term) * mean_t ||k_t - k_t^cmd|| + I_term,   k in {v, w}
    eta   = (2 eta_v + eta_w) / 3
v is the planar body velocity (v_x, v_y) in m/s against (v_x^cmd, 0); w the yaw rate in
rad/s against 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.tasks import NUM_LEVELS, TERRAINS
from sim.terrains import TERRAIN_SPECS

PAPER_COLUMNS = ("F", "A", "D", "G", "CU", "CD", "SL*", "R*")  # its tables' column order


def _protocol_terrains() -> dict[str, tuple[str, ...]]:
    by_label: dict[str, tuple[str, ...]] = {}
    for spec in TERRAIN_SPECS:
        by_label[spec.label] = (*by_label.get(spec.label, ()), spec.name)
    rank = {label: k for k, label in enumerate(PAPER_COLUMNS)}
    return dict(sorted(by_label.items(), key=lambda kv: rank.get(kv[0], len(rank))))


# protocol label -> the env terrains its episodes run on (cycled over episodes): the
# terrains sharing a label (SL*: slope up and down) are one protocol terrain; the paper's
# columns in its order, any other label after them in registry order
PROTOCOL_TERRAINS: dict[str, tuple[str, ...]] = _protocol_terrains()
SEEN_TERRAINS: tuple[str, ...] = tuple(s.label for s in TERRAIN_SPECS if s.train)  # trained on
COMMANDS_VX: tuple[float, ...] = (0.5, 0.75, 1.0)  # m/s
LEVEL_BUCKETS: dict[str, tuple[int, ...]] = {"0-1": (0, 1), "2-3": (2, 3), "4-5": (4, 5)}


@dataclass(frozen=True)
class EpisodeSpec:
    """One episode of the protocol: what it runs and on which env terrain."""

    terrain: str  # protocol label, e.g. "CU"
    level: int
    vx: float  # commanded forward velocity, m/s
    episode: int  # 0.. per (terrain, level, command)
    env_terrain: str  # the env's terrain name, e.g. "climb_up"

    @property
    def terrain_id(self) -> int:
        return TERRAINS.index(self.env_terrain)


def protocol_grid(
    episodes: int = 15,
    terrains: tuple[str, ...] = tuple(PROTOCOL_TERRAINS),
    levels: tuple[int, ...] = tuple(range(NUM_LEVELS)),
    commands: tuple[float, ...] = COMMANDS_VX,
) -> list[EpisodeSpec]:
    """Every (terrain, level, command, episode) of the protocol, in that nesting order.
    Raises ValueError naming an unknown terrain label or a level outside 0-5."""
    unknown = [t for t in terrains if t not in PROTOCOL_TERRAINS]
    if unknown:
        raise ValueError(f"unknown terrain(s) {unknown}; known {list(PROTOCOL_TERRAINS)}")
    bad = [lv for lv in levels if not 0 <= lv < NUM_LEVELS]
    if bad:
        raise ValueError(f"level(s) {bad} outside 0..{NUM_LEVELS - 1}")
    if episodes < 1:
        raise ValueError(f"episodes must be at least 1, got {episodes}")
    return [
        EpisodeSpec(t, lv, vx, e, PROTOCOL_TERRAINS[t][e % len(PROTOCOL_TERRAINS[t])])
        for t in terrains
        for lv in levels
        for vx in commands
        for e in range(episodes)
    ]


@dataclass
class EpisodeRecord:
    """What one evaluation episode measured."""

    terrain: str  # protocol label
    level: int
    vx: float  # commanded forward velocity, m/s
    terminated: bool  # ended early by a failure condition (I_term)
    success: bool  # the curriculum's success rule (goal reached or half the tile crossed)
    lin_vel_error: float  # mean_t ||(v_x, v_y)_t - (v_x^cmd, 0)||, m/s
    ang_vel_error: float  # mean_t |w_z,t - 0|, rad/s
    length: int  # policy steps

    @property
    def eta_v(self) -> float:
        return tracking_term(self.lin_vel_error, self.terminated)

    @property
    def eta_w(self) -> float:
        return tracking_term(self.ang_vel_error, self.terminated)

    @property
    def eta(self) -> float:
        return combined_tracking_error(self.eta_v, self.eta_w)


def tracking_term(mean_error: float, terminated: bool) -> float:
    """eta_k = (1 - I_term) * mean_t ||k_t - k_t^cmd|| + I_term."""
    i = float(terminated)
    return (1.0 - i) * mean_error + i


def combined_tracking_error(eta_v: float, eta_w: float) -> float:
    """eta = (2 eta_v + eta_w) / 3."""
    return (2.0 * eta_v + eta_w) / 3.0


def level_bucket(level: int) -> str:
    """The Table 2 column group of a level: "0-1", "2-3" or "4-5"."""
    for name, levels in LEVEL_BUCKETS.items():
        if level in levels:
            return name
    raise ValueError(f"level {level} outside 0..{NUM_LEVELS - 1}")


def eta_summary(records: list[EpisodeRecord]) -> dict[tuple[str, str], tuple[float, float, int]]:
    """(terrain, bucket) -> (mean eta, std eta, episodes) over the records (std: population)."""
    groups: dict[tuple[str, str], list[float]] = {}
    for r in records:
        groups.setdefault((r.terrain, level_bucket(r.level)), []).append(r.eta)
    return {k: (float(np.mean(v)), float(np.std(v)), len(v)) for k, v in groups.items()}


def success_summary(records: list[EpisodeRecord]) -> dict[str, tuple[float, int]]:
    """terrain -> (success rate in %, episodes) over all its levels and commands."""
    groups: dict[str, list[bool]] = {}
    for r in records:
        groups.setdefault(r.terrain, []).append(r.success)
    return {k: (100.0 * float(np.mean(v)), len(v)) for k, v in groups.items()}
