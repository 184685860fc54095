"""The learner service without a router: pacing, chunk checks, the curriculum levels it
keeps; its inbox (``services/learner/inbox.py``) without Zenoh at all."""

from __future__ import annotations

import numpy as np
import pytest
from batches import small_config

from common.messages import RolloutHeader
from services.learner.inbox import Chunk, RolloutInbox
from services.learner.service import LearnerService


def chunk(actor: str, envs: int, steps: int) -> Chunk:
    header = RolloutHeader(
        actor=actor, session="0" * 16, chunk=0, policy_version=0, num_steps=steps, num_envs=envs,
        num_students=0, seconds=1.0,
    )  # fmt: skip
    return Chunk(header, {"rewards": np.zeros((steps, envs), np.float32)})


@pytest.mark.parametrize(
    ("batch", "actors", "expected"),
    [
        (48, 1, 1),  # one chunk a batch
        (96, 2, 1),  # two actors share a two-chunk batch
        (100, 2, 2),  # a share is rounded up: the batch is always filled
        (192, 2, 2),
    ],
)
def test_actors_are_asked_for_their_share_of_a_batch(tmp_path, batch, actors, expected) -> None:
    steps = 8
    cfg = small_config(trainer={"steps_per_env": steps}, cluster={"learner_batch_env_steps": batch})
    learner = LearnerService(cfg, tmp_path, "tcp/127.0.0.1:1", metrics_port=0)
    chunks = [chunk(f"actor-{i}", 6, steps) for i in range(actors)]
    assert learner._chunks_per_actor(chunks) == expected


def test_a_chunk_with_unknown_task_ids_is_refused_on_arrival(tmp_path) -> None:
    from batches import random_batch

    from common.channels import ROLLOUT
    from common.wire import DecodeError, encode
    from services.learner.service import decode_chunk

    steps, envs = 8, 12
    cfg = small_config(
        trainer={"steps_per_env": steps}, cluster={"learner_batch_env_steps": steps * envs}
    )
    learner = LearnerService(cfg, tmp_path, "tcp/127.0.0.1:1", metrics_port=0)

    def message(tasks: int) -> bytes:
        batch = random_batch(cfg, t=steps, n=envs, s=2, tasks=tasks)
        header = RolloutHeader(
            actor="a", session="0" * 16, chunk=0, policy_version=0, num_steps=steps, num_envs=envs,
            num_students=2, seconds=1.0,
        )  # fmt: skip
        arrays = {f: getattr(batch, f).numpy() for f in batch.__dataclass_fields__}
        return encode(ROLLOUT, header, arrays)

    # task ids are bounded at decode, on the Zenoh thread, with numpy
    with pytest.raises(DecodeError) as err:
        decode_chunk(message(tasks=10), cfg)
    assert err.value.reason == "bad_array" and "task" in err.value.detail
    learner._arrive(decode_chunk(message(tasks=6), cfg))
    chunks, batch = learner.next_batch(timeout_s=0.1)
    assert len(chunks) == 1 and int(batch.task.max()) == 5
    assert learner.drops.counts() == {}


def test_the_highest_curriculum_level_held_is_kept_in_checkpoints_for_the_evaluation(
    tmp_path,
) -> None:
    from common.channels import CURRICULUM_SUMMARY
    from common.messages import CurriculumSummary
    from common.wire import encode
    from evaluation.__main__ import Method, max_levels

    cfg = small_config()
    learner = LearnerService(cfg, tmp_path, "tcp/127.0.0.1:1", metrics_port=0)

    def summary(counts: dict[str, list[int]]) -> bytes:
        return encode(CURRICULUM_SUMMARY, CurriculumSummary(
            mean_level={k: 0.0 for k in counts}, level_counts=counts,
            success_rate={k: 0.0 for k in counts}, episodes={k: 1 for k in counts},
            free_slots=0, leased_slots=2,
        ))  # fmt: skip

    learner._take_summary(summary({"gap": [1, 0, 0, 1, 0, 0], "flat": [2, 0, 0, 0, 0, 0]}))
    learner._take_summary(summary({"gap": [1, 1, 0, 0, 0, 0], "flat": [0, 2, 0, 0, 0, 0]}))
    learner._take_summary(b"\x00not a summary")  # dropped and counted, nothing changes
    assert learner.max_level == {"gap": 3, "flat": 1}  # gap held level 3 once, flat 1 now
    path = learner.save()
    assert max_levels(Method("m", path, cfg)) == {"gap": 3, "flat": 1}
    # a restarted learner continues from the checkpoint's record
    again = LearnerService(cfg, tmp_path, "tcp/127.0.0.1:1", metrics_port=0)
    assert again.max_level == {"gap": 3, "flat": 1}


def test_chunks_done_counts_queued_and_unarrived_chunks_as_in_flight_and_dropped_ones_not(
    tmp_path,
) -> None:
    """What the actors' pacing window reads: last received less still queued."""
    from batches import random_batch

    steps, envs = 8, 6
    cfg = small_config(
        trainer={"steps_per_env": steps}, cluster={"learner_batch_env_steps": steps * envs}
    )
    learner = LearnerService(cfg, tmp_path, "tcp/127.0.0.1:1", metrics_port=0)
    batch = random_batch(cfg, t=steps, n=envs, s=1)
    arrays = {f: getattr(batch, f).numpy() for f in batch.__dataclass_fields__}

    def arrive(number: int, version: int = 0) -> None:
        header = RolloutHeader(
            actor="a", session="0" * 16, chunk=number, policy_version=version,
            num_steps=steps, num_envs=envs, num_students=1, seconds=1.0,
        )  # fmt: skip
        learner._arrive(Chunk(header, arrays))

    done = learner.inbox.chunks_done
    assert done() == {}  # nothing received: the actor counts nothing
    for n in range(3):
        arrive(n)
    assert done() == {"a": -1}  # chunks 0-2 all queued: all in flight
    chunks, _ = learner.next_batch(timeout_s=0.1)  # one chunk is a batch
    assert [c.header.chunk for c in chunks] == [0]
    assert done() == {"a": 0}
    arrive(3, version=5)  # made by weights newer than the learner's: dropped on arrival
    assert learner.drops.counts() == {("rollout", "future_version"): 1}
    assert done() == {"a": 1}  # 2 queued, 3 dropped: 2 in flight of 0..3
    learner.next_batch(timeout_s=0.1)
    learner.next_batch(timeout_s=0.1)
    assert done() == {"a": 3}  # the actor has nothing in flight
    arrive(0)  # the actor restarted: its numbers begin again
    assert done() == {"a": -1}
    learner.inbox.forget("a")  # its liveliness token went away, one chunk still queued
    assert done() == {}
    chunks, _ = learner.next_batch(timeout_s=0.1)  # the queued chunk is still learned from
    assert [c.header.chunk for c in chunks] == [0]
    assert done() == {} and learner.inbox.queued_of() == {}
    arrive(1)  # a chunk it sent before it went, arriving late
    assert done() == {}
    learner.next_batch(timeout_s=0.1)
    assert learner.inbox.queued_of() == {}


def test_a_share_fills_the_batch_when_actors_send_chunks_of_different_sizes(tmp_path) -> None:
    steps = 8
    cfg = small_config(trainer={"steps_per_env": steps}, cluster={"learner_batch_env_steps": 520})
    learner = LearnerService(cfg, tmp_path, "tcp/127.0.0.1:1", metrics_port=0)
    chunks = [chunk("big", 12, steps)] * 3 + [chunk("small", 1, steps)]  # 96 and 8 env-steps
    share = learner._chunks_per_actor(chunks)
    assert share * (96 + 8) >= 520 and share == 5  # a share from each actor fills it


def test_a_full_disk_is_counted_and_training_goes_on_with_the_old_checkpoints(
    tmp_path, monkeypatch
) -> None:
    """``torch.save`` on a full disk raises RuntimeError: the learner logs and counts it,
    leaves no temp file, keeps its earlier checkpoint and can save again later."""
    import torch

    from cts.storage.checkpoint import list_checkpoints, load_checkpoint

    cfg = small_config()
    learner = LearnerService(cfg, tmp_path, "tcp/127.0.0.1:1", metrics_port=0)
    learner.iteration = 2
    first = learner.save()
    assert first is not None
    real_save = torch.save

    def full_disk(obj, f, *args, **kwargs) -> None:
        f.write(b"partial")
        raise RuntimeError("[enforce fail at inline_container.cc] No space left on device")

    monkeypatch.setattr(torch, "save", full_disk)
    learner.iteration = 4
    assert learner.save() is None
    failures = learner.metrics.checkpoint_failures.labels(cfg.name, "write_error")._value.get()
    assert failures == 1
    ckpt_dir = tmp_path / "checkpoints"
    assert list_checkpoints(ckpt_dir) == [first]
    assert not [p for p in ckpt_dir.iterdir() if ".tmp" in p.name]
    assert load_checkpoint(first)["iteration"] == 2
    monkeypatch.setattr(torch, "save", real_save)  # the disk has room again
    learner.iteration = 6
    assert learner.save() is not None and len(list_checkpoints(ckpt_dir)) == 2


def test_a_second_session_of_an_id_takes_over_its_pacing_when_the_first_goes(tmp_path) -> None:
    """Two live sessions of one id (a restart while the dead process's token lasts): only
    the first one's chunks count; when its token goes the second's do, and the id stays
    paced (it is in ``chunks_done``)."""
    from types import SimpleNamespace

    import zenoh

    from common.keys import Keys

    cfg = small_config(trainer={"steps_per_env": 8}, cluster={"learner_batch_env_steps": 1000})
    learner = LearnerService(cfg, tmp_path, "tcp/127.0.0.1:1", metrics_port=0)
    keys = Keys(cfg.name)
    old, new = "1" * 16, "2" * 16

    def token(session: str, kind: zenoh.SampleKind) -> None:
        learner._on_actor_alive(SimpleNamespace(key_expr=keys.alive("actor", "a", session),
                                                kind=kind))  # fmt: skip

    def refused(session: str, number: int) -> str | None:
        header = chunk("a", 6, 8).header.model_copy(update={"session": session, "chunk": number})
        return learner.inbox.refused(keys.rollout("a"), header)

    token(old, zenoh.SampleKind.PUT)
    token(new, zenoh.SampleKind.PUT)
    assert refused(old, 0) is None and refused(new, 0) == "id_in_use"
    token(old, zenoh.SampleKind.DELETE)
    assert refused(new, 0) is None
    learner._arrive(chunk("a", 6, 8))
    assert "a" in learner.inbox.chunks_done() and not learner.inbox.is_gone("a")
    token(new, zenoh.SampleKind.DELETE)
    assert refused(new, 1) == "no_token" and learner.inbox.is_gone("a")


def test_the_inbox_holds_what_its_limits_allow_and_refuses_the_rest() -> None:
    """Without Zenoh and without a learner: admission by env-steps and bytes, a reason of
    the caller's, and what a take gives back."""
    inbox = RolloutInbox(max_env_steps=100, max_bytes=10_000)
    big = chunk("a", 6, 8)  # 48 env-steps
    big.nbytes = 4_000
    assert inbox.admit(big) is None and inbox.admit(big) is None  # 96 env-steps, 8 kB
    assert inbox.admit(big) == "queue_full"  # 144 > 100 env-steps
    assert inbox.admit(chunk("b", 6, 8), refused="stale") == "stale"
    assert (inbox.queued_steps, inbox.queued_bytes) == (96, 8_000)
    assert inbox.queued_of() == {"a": 2} and set(inbox.chunks_done()) == {"a", "b"}
    assert inbox.take(0.1) is big and inbox.take(0.1) is big
    assert inbox.take(0.01) is None and (inbox.queued_steps, inbox.queued_bytes) == (0, 0)
    wide = chunk("c", 100, 1)
    wide.nbytes = 20_000  # within the env-steps, beyond the bytes
    assert inbox.admit(wide) == "queue_full"
