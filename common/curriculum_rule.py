"""The paper's probabilistic terrain curriculum, one episode at a time.

    "After a successful episode the robot advances to the next, harder level with
    probability 80 %, and with probability 20 % it is reset to a uniformly random easier
    level. After a failed episode it is reset completely to the first level with
    probability 10 %, and otherwise downgraded by one level."

Success and failure are decided by the env (``sim.env.classify_episode``);
an episode that is neither (it travelled at least half the commanded distance without
reaching the goal) keeps its level.

Whoever runs the env draws the next level (``next_level``) as the episode ends, before the
env resets, so the new level applies to the very next episode: the actor in the cluster,
the in-process trainer alone. The curriculum service only records the transitions the
outcomes report, after checking each one with ``is_allowed``.
"""

from __future__ import annotations

import numpy as np

from common.tasks import NUM_LEVELS

P_ADVANCE = 0.8  # after a success: one level up (else a uniformly random easier level)
P_FULL_RESET = 0.1  # after a failure: back to level 0 (else one level down)


def next_level(
    level: int,
    success: bool,
    failure: bool,
    rng: np.random.Generator,
    num_levels: int = NUM_LEVELS,
) -> int:
    """The level of a slot's next episode after an episode at ``level``.

    After a success: with 80 % one level up (capped at the top level ``num_levels - 1``),
    with 20 % a uniformly random level strictly below ``level`` (level 0 stays 0). After a
    failure: with 10 % a complete reset to level 0, otherwise one level down (floor 0).
    Neither success nor failure: the level is kept (no random number is drawn).
    """
    if not 0 <= level < num_levels:
        raise ValueError(f"level {level} outside 0..{num_levels - 1}")
    if success and failure:
        raise ValueError("an episode cannot be both a success and a failure")
    if success:
        if rng.random() < P_ADVANCE:
            return min(level + 1, num_levels - 1)
        return int(rng.integers(0, level)) if level > 0 else 0
    if failure:
        if rng.random() < P_FULL_RESET:
            return 0
        return max(level - 1, 0)
    return level


def is_allowed(
    level: int, new_level: int, success: bool, failure: bool, num_levels: int = NUM_LEVELS
) -> bool:
    """Whether ``next_level`` can move a slot from ``level`` to ``new_level`` after an
    episode with this result (both levels within 0..``num_levels - 1``)."""
    if not (0 <= level < num_levels and 0 <= new_level < num_levels) or (success and failure):
        return False
    if success:
        return new_level == min(level + 1, num_levels - 1) or new_level < max(level, 1)
    if failure:
        return new_level in (0, max(level - 1, 0))
    return new_level == level
