"""What ends an episode early: one function of the step's state, the env keeps the result.

The causes, in the order a step checks them (the first that holds is the one recorded):
a physics blow-up, trunk contact, hip or thigh contact (only with
``termination.leg_contact_ends``), tilt beyond ``termination.max_tilt_deg`` and a fall of
``termination.fall_depth`` below the terrain's reference height; ``timeout`` is the end of
an episode that none of them ended.
"""

from __future__ import annotations

import numpy as np

from sim.config import TerminationConfig

END_CAUSES = ("blow_up", "trunk_contact", "leg_contact", "tilt", "fall", "timeout")
NO_FAILURE = len(END_CAUSES) - 1  # the index of "timeout": nothing failed


def failure_causes(
    t: TerminationConfig,
    blown: np.ndarray,
    body_force: np.ndarray,
    gravity: np.ndarray,
    base_z: np.ndarray,
    floor_z: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """(each env's first failure cause, an index into ``END_CAUSES`` with ``NO_FAILURE``
    where none holds, [N] int8; whether a hip or thigh touched, [N] bool) from: physics blown
    up [N] bool, contact force magnitudes [N, 13] (trunk, hips, thighs, calves; N), the
    gravity direction in the base frame [N, 3], the base height [N] and the terrain's
    reference floor under it [N] (m)."""
    legs = (body_force[:, 1:9] > t.contact_force).any(1)  # hips and thighs
    causes = (
        blown,
        body_force[:, 0] > t.contact_force,
        legs & t.leg_contact_ends,
        gravity[:, 2] > -np.cos(np.deg2rad(t.max_tilt_deg)),
        base_z < floor_z - t.fall_depth,
    )
    cause = np.full(blown.shape[0], NO_FAILURE, np.int8)
    for k in range(len(causes) - 1, -1, -1):  # the first cause that holds wins
        cause[causes[k]] = k
    return cause, legs
