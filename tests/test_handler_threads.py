"""Message handlers run on Zenoh's threads and must not run torch ops there: a torch op on a
second thread starts an OpenMP team for it, which slows every later update on the main
thread (benchmarks/bench_thread_teams.py). Decoding may wrap arrays as tensors, no more."""

from __future__ import annotations

from collections.abc import Callable

from batches import random_batch, small_config
from torch.overrides import TorchFunctionMode

from common.channels import ROLLOUT
from common.messages import RolloutHeader
from common.wire import encode
from cts.modules.cts_policy import CTSPolicy
from services.actor.service import decode_weights
from services.learner.service import chunk_batch, decode_chunk, weights_message


class TorchOps(TorchFunctionMode):
    """Records the torch operations run under it (attribute reads such as ``.dtype`` aside)."""

    def __init__(self) -> None:
        super().__init__()
        self.ops: set[str] = set()

    def __torch_function__(self, func, types, args=(), kwargs=None):
        name = getattr(func, "__name__", str(func))
        if name != "__get__":
            self.ops.add(name)
        return func(*args, **(kwargs or {}))


def torch_ops(work: Callable[[], object]) -> set[str]:
    with TorchOps() as rec:
        work()
    return rec.ops


def test_rollout_and_weights_decoding_run_no_torch_ops() -> None:
    cfg = small_config()
    t, n = cfg.trainer.steps_per_env, 64
    batch = random_batch(cfg, t=t, n=n, s=8)
    header = RolloutHeader(
        actor="a", session="0" * 16, chunk=0, policy_version=0, num_steps=t, num_envs=n,
        num_students=8, seconds=1,
    )  # fmt: skip
    arrays = {f: getattr(batch, f).numpy() for f in batch.__dataclass_fields__}
    rollout = encode(ROLLOUT, header, arrays)
    policy = CTSPolicy(cfg.policy, cfg.env)
    shapes = {k: (v.dtype, tuple(v.shape)) for k, v in policy.state_dict().items()}
    weights = weights_message(policy, "0" * 16, 3)

    assert torch_ops(lambda: decode_chunk(rollout, cfg)) == set()
    limit = cfg.cluster.max_message_bytes
    assert torch_ops(lambda: decode_weights(weights, shapes, limit)) == set()
    # the checks left for the learner's own thread do run torch ops, and are seen
    chunk = decode_chunk(rollout, cfg)
    assert "isfinite" in torch_ops(lambda: chunk_batch(chunk, cfg))
