"""The tasks and terrains every part of the system names, and the curriculum's levels.

Ids are positions: the training tasks first (one critic head and one reward column each),
the evaluation-only terrains after them (they never reach a critic). The simulator's
terrain registry (``sim.terrains.TERRAIN_SPECS``) has one entry per name here, in this
order, and checks it when it is imported.
"""

from __future__ import annotations

NUM_LEVELS = 6  # curriculum difficulty levels per terrain, 0 (easiest) .. 5
TRAIN_TASKS: tuple[str, ...] = ("flat", "ascend", "descend", "gap", "climb_up", "climb_down")
EVAL_TERRAINS: tuple[str, ...] = ("rough", "slope_up", "slope_down")
TERRAINS: tuple[str, ...] = TRAIN_TASKS + EVAL_TERRAINS
TEACHER, STUDENT = 0, 1  # the env groups
