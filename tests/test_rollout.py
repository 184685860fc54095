"""The rollout table: validation, wire specs and the assembly of chunks read one table."""

from __future__ import annotations

from dataclasses import fields

import torch
from batches import random_batch, small_config

from cts.storage.rollout import RolloutBatch, concat_envs, rollout_dims, rollout_specs


def test_the_wire_specs_cover_every_field_with_its_shape() -> None:
    cfg = small_config()
    specs = rollout_specs(cfg)
    assert list(specs) == [f.name for f in fields(RolloutBatch)]
    b = random_batch(cfg, t=4, n=3, s=1)
    dims = {"T": 4, "T1": 5, "N": 3, "S": 1}
    assert rollout_dims(4, 3, 1) == dims
    for name, spec in specs.items():
        assert tuple(getattr(b, name).shape) == spec.resolve(dims), name
        assert str(getattr(b, name).dtype) == f"torch.{spec.dtype}", name


def test_chunks_go_side_by_side_with_their_student_columns_offset() -> None:
    cfg = small_config()
    torch.manual_seed(0)
    a, b = random_batch(cfg, t=4, n=3, s=1), random_batch(cfg, t=4, n=5, s=2)
    both = concat_envs([a, b])
    both.validate(cfg)
    assert both.num_envs == 8 and both.student_ids.shape == (3,)
    torch.testing.assert_close(both.proprio[:, 3:], b.proprio)
    torch.testing.assert_close(both.depth[:, :1], a.depth)
    torch.testing.assert_close(both.hidden0[1:], b.hidden0)
    assert both.student_ids.tolist() == [*a.student_ids.tolist(), *(b.student_ids + 3).tolist()]
    assert both.student[:, both.student_ids].any()
