"""How far an actor may run ahead of the learner: a credit of chunks per weights version.

The learner asks each actor for its share of a batch per version (``WeightsHeader.
chunks_per_actor``). Each new version adds that share to the actor's credit, which is
capped at the share plus ``ahead`` chunks; a chunk sent spends one, and with no credit left
the actor waits for the next version. ``ahead`` = 1 (``cluster.max_policy_lag`` > 0) lets
the actors collect the next batch while the learner updates: the first version gets one
share more, every later one exactly one share, so the actors send chunks as fast as the
learner takes them and a chunk waits at most about one update for it. A limit per version
("share + 1 on every version") would let actors that outrun the learner send two shares
per version, and the surplus would sit in the learner's queue until it went stale.
``ahead`` = 0 is the hand-off: a share, then wait for the update.
"""

from __future__ import annotations


class ChunkCredit:
    def __init__(self, ahead: int) -> None:
        if ahead < 0:
            raise ValueError(f"ahead must be >= 0, got {ahead}")
        self.ahead = ahead
        self.share = 0  # chunks per version; 0: no limit
        self.left = ahead  # chunks that may still be sent
        self.version = -1

    def new_version(self, version: int, share: int) -> None:
        """Weights ``version`` swapped in, with the learner's ``share`` (0: no limit). A
        jump over several versions grants one share for each (a restarted learner's lower
        version, one share)."""
        steps = max(version - self.version, 1) if self.version >= 0 else 1
        self.share, self.version = share, version
        self.left = min(self.left + steps * share, share + self.ahead)

    def may_send(self) -> bool:
        return self.share == 0 or self.left > 0

    def sent(self) -> None:
        self.left -= 1
