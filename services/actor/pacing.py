"""How far an actor may run ahead of the learner: a window of chunks in flight.

A chunk is in flight from the moment the actor sends it until the learner has used it in a
batch or dropped it. Each weights message carries the actor's share of a batch
(``WeightsHeader.chunks_per_actor``) and, per actor, a chunk number up to which the
learner is done with its chunks (``chunks_done``: its last chunk received less those
still queued). The actor sends while fewer than its share plus
``ahead`` chunks are in flight, and otherwise waits for the next weights. With ``ahead`` = 1
(``cluster.chunks_ahead``, the default, when ``cluster.max_policy_lag`` > 0) the actors
collect the next batch while the learner updates on this one, so a chunk waits about one
update and is used one version old; with ``ahead`` = 0 (``max_policy_lag`` 0) they hand
off: a share, then wait for the update. A larger ``ahead`` lets a fast actor run further
ahead, at the cost of a larger lag.

The window closes the loop on what the learner actually took. A limit per version ("a
share + 1 chunks on every version") is open: a fast actor sends two shares per version, and
any surplus (the chunks sent while a learner starts up, say) stays in the learner's queue
for good, so every chunk waits for as many updates as the surplus holds batches.
"""

from __future__ import annotations

from common.config import ClusterConfig


def pacing_ahead(cluster: ClusterConfig) -> int:
    """Chunks beyond its share an actor may have in flight: ``chunks_ahead``, or 0 for the
    hand-off (``max_policy_lag`` 0), where any chunk sent during an update goes stale."""
    return cluster.chunks_ahead if cluster.max_policy_lag > 0 else 0


class ChunkWindow:
    def __init__(self, ahead: int) -> None:
        if ahead < 0:
            raise ValueError(f"ahead must be >= 0, got {ahead}")
        self.ahead = ahead
        self.share = 0  # the learner's wish; 0: no limit
        self.last_sent = -1  # number of the last chunk sent
        self.done = -1  # the learner is done with this actor's chunks up to this number

    def on_weights(self, share: int, done: int | None) -> None:
        """Weights swapped in with the learner's ``share`` and its ``done`` for this actor.
        None (the learner has done with none of this actor's chunks: it is new, or the
        learner restarted and lost its queue) counts nothing as in flight."""
        self.share = share
        self.done = self.last_sent if done is None else done

    def in_flight(self) -> int:
        return max(self.last_sent - self.done, 0)

    def may_send(self) -> bool:
        return self.share == 0 or self.in_flight() < self.share + self.ahead

    def sent(self, chunk: int) -> None:
        self.last_sent = chunk
