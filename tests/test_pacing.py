"""The actors' window of chunks in flight, against a simulated learner."""

from __future__ import annotations

import math

import pytest

from common.config import ClusterConfig
from services.actor.pacing import ChunkWindow, pacing_ahead


class Sim:
    """One actor and a learner taking ``share`` chunks a batch from a FIFO queue."""

    def __init__(self, ahead: int, share: int) -> None:
        self.w, self.share = ChunkWindow(ahead), share
        self.queue: list[tuple[int, int]] = []  # (chunk number, version it was made with)
        self.version, self.next_chunk, self.done = 0, 0, None
        self.w.on_weights(share, None)

    def send_while_allowed(self, most: int = 50) -> int:
        n = 0
        while self.w.may_send() and n < most:
            self.queue.append((self.next_chunk, self.version))
            self.w.sent(self.next_chunk)
            self.next_chunk += 1
            n += 1
        return n

    def update(self) -> list[int]:
        """The learner takes a batch (if it has one), updates, publishes; the policy lags of
        the chunks it used."""
        if len(self.queue) < self.share:
            return []
        batch, self.queue = self.queue[: self.share], self.queue[self.share :]
        self.version += 1
        self.done = batch[-1][0]
        self.w.on_weights(self.share, self.done)
        return [self.version - 1 - v for _, v in batch]


@pytest.mark.parametrize("share", [1, 2, 3])
@pytest.mark.parametrize("ahead", [1, 2, 4])
def test_a_window_bounds_the_lag_and_the_queue(ahead: int, share: int) -> None:
    sim = Sim(ahead=ahead, share=share)
    lags = []
    for _ in range(30):  # a learner slower than the actor: the actor always fills its window
        sim.send_while_allowed()
        lags += sim.update()
        assert len(sim.queue) <= ahead
    # after the first batches the oldest waiting chunk is ceil(ahead / share) versions old
    assert max(lags[5 * share :]) == math.ceil(ahead / share)


def test_hand_off_needs_no_chunks_ahead() -> None:
    assert pacing_ahead(ClusterConfig(max_policy_lag=0, chunks_ahead=4)) == 0
    assert pacing_ahead(ClusterConfig(max_policy_lag=4, chunks_ahead=2)) == 2


def test_a_surplus_is_used_up_instead_of_kept() -> None:
    sim = Sim(ahead=1, share=2)
    for _ in range(6):  # the actor sent extra chunks while the learner started (timeouts)
        sim.queue.append((sim.next_chunk, 0))
        sim.w.sent(sim.next_chunk)
        sim.next_chunk += 1
    assert sim.send_while_allowed() == 0  # the window is full
    for _ in range(10):
        sim.update()
        sim.send_while_allowed()
    sim.update()
    assert len(sim.queue) <= 1  # as without the surplus: the window, less a batch


def test_hand_off_sends_a_share_then_waits_for_the_update() -> None:
    sim = Sim(ahead=0, share=2)
    for _ in range(5):
        assert sim.send_while_allowed() == 2
        assert sim.update() == [0, 0]  # made by the very weights the learner updates
        assert sim.queue == []


def test_unknown_to_the_learner_means_nothing_in_flight() -> None:
    w = ChunkWindow(ahead=1)
    w.on_weights(1, None)
    w.sent(0)
    w.sent(1)
    assert not w.may_send()
    w.on_weights(1, None)  # a restarted learner: its queue is gone
    assert w.in_flight() == 0 and w.may_send()
    w.on_weights(1, 500)  # this actor restarted under an id the learner knows
    assert w.in_flight() == 0 and w.may_send()


def test_no_share_means_no_limit() -> None:
    w = ChunkWindow(ahead=1)
    w.on_weights(0, None)
    for i in range(20):
        assert w.may_send()
        w.sent(i)


def test_negative_ahead_is_refused() -> None:
    with pytest.raises(ValueError, match="ahead"):
        ChunkWindow(ahead=-1)


def test_a_window_beyond_the_allowed_lag_is_refused() -> None:
    with pytest.raises(ValueError, match="chunks_ahead 5 exceeds max_policy_lag 4"):
        ClusterConfig(max_policy_lag=4, chunks_ahead=5)
    assert ClusterConfig(max_policy_lag=0, chunks_ahead=5).chunks_ahead == 5  # hand-off: unused


def test_an_actor_keeps_its_own_levels_of_the_slots_it_already_runs() -> None:
    """``ActorService``'s slot reply, decoded and merged without Zenoh: a slot this actor
    already runs keeps the level it drew, whichever env the reply gives it; a reply with
    a slot count other than the envs' is refused."""
    from types import SimpleNamespace

    import numpy as np
    import pytest
    from batches import small_config

    from common.channels import ASSIGNMENTS
    from common.messages import Assignments, SlotAssignment
    from common.wire import DecodeError, encode
    from services.actor.service import ActorService

    cfg = small_config()
    actor = ActorService("a1", cfg.name, "tcp/127.0.0.1:1")
    levels = np.array([4, 2, 0])
    actor.cfg = cfg
    actor.env = SimpleNamespace(num_envs=3, next_assignment=lambda: (None, levels, None))
    actor.pending_slot = np.array([7, 9, -1])  # envs 0 and 1 run slots 7 and 9
    leased = [SlotAssignment(slot=s, task=0, level=1, group=0) for s in (9, 7, 12)]
    payload = encode(ASSIGNMENTS, Assignments(actor="a1", slots=leased))
    merged = actor._keep_our_levels(actor._decode_slots(payload))
    assert [(a.slot, a.level) for a in merged] == [(9, 2), (7, 4), (12, 1)]
    short = encode(ASSIGNMENTS, Assignments(actor="a1", slots=leased[:2]))
    with pytest.raises(DecodeError, match="2 slots for 3 envs"):
        actor._decode_slots(short)
