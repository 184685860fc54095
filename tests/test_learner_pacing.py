"""How many chunks the learner asks of each actor per weights version."""

from __future__ import annotations

import numpy as np
import pytest
from batches import small_config

from common.messages import RolloutHeader
from services.learner.service import Chunk, LearnerService


def chunk(actor: str, envs: int, steps: int) -> Chunk:
    header = RolloutHeader(
        actor=actor, chunk=0, policy_version=0, num_steps=steps, num_envs=envs,
        num_students=0, seconds=1.0,
    )  # fmt: skip
    return Chunk(header, {"rewards": np.zeros((steps, envs), np.float32)})


@pytest.mark.parametrize(
    ("lag", "batch", "actors", "expected"),
    [
        (4, 48, 1, 2),  # one chunk a batch, plus one collected during the update
        (0, 48, 1, 1),  # hand-off: the share only, then wait for the new weights
        (4, 96, 2, 2),  # two actors share a two-chunk batch
        (0, 96, 2, 1),
        (0, 100, 2, 2),  # a share is rounded up: the batch is always filled
    ],
)
def test_actors_are_asked_for_their_share_plus_one_unless_they_hand_off(
    tmp_path, lag, batch, actors, expected
) -> None:
    steps = 8
    cfg = small_config(
        trainer={"steps_per_env": steps},
        cluster={"max_policy_lag": lag, "learner_batch_env_steps": batch},
    )
    learner = LearnerService(cfg, tmp_path, "tcp/127.0.0.1:1", metrics_port=0)
    chunks = [chunk(f"actor-{i}", 6, steps) for i in range(actors)]
    assert learner._chunks_per_actor(chunks) == expected
