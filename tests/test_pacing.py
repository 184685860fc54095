"""The actors' chunk credit: one share per weights version, plus ``ahead`` chunks once."""

from __future__ import annotations

import pytest

from services.actor.pacing import ChunkCredit


def sends(credit: ChunkCredit, most: int = 100) -> int:
    """Chunks sent before the actor has to wait."""
    n = 0
    while credit.may_send() and n < most:
        credit.sent()
        n += 1
    return n


def test_a_slow_learner_gets_one_share_per_version_after_the_first() -> None:
    c = ChunkCredit(ahead=1)
    c.new_version(0, share=2)
    assert sends(c) == 3  # its share and one to collect during the update
    for v in range(1, 6):  # the actor always waits: exactly one share per version
        c.new_version(v, share=2)
        assert sends(c) == 2


def test_a_fast_learner_never_lets_the_credit_pile_up() -> None:
    c = ChunkCredit(ahead=1)
    for v in range(10):  # versions arrive faster than the actor spends its credit
        c.new_version(v, share=2)
    assert c.left == 3
    c.new_version(20, share=2)  # a jump over versions: still capped
    assert sends(c) == 3


def test_partly_spent_credit_carries_over() -> None:
    c = ChunkCredit(ahead=1)
    c.new_version(0, share=2)
    c.sent()  # one of three sent when the next version arrives
    c.new_version(1, share=2)
    assert sends(c) == 3  # 2 left + 2 granted, capped at 3
    c.new_version(2, share=2)
    assert sends(c) == 2


def test_hand_off_sends_a_share_then_waits() -> None:
    c = ChunkCredit(ahead=0)
    for v in range(3):
        c.new_version(v, share=2)
        assert sends(c) == 2


def test_no_share_means_no_limit() -> None:
    c = ChunkCredit(ahead=1)
    c.new_version(0, share=0)
    assert sends(c, most=50) == 50


def test_a_restarted_learner_grants_one_share() -> None:
    c = ChunkCredit(ahead=1)
    c.new_version(40, share=1)
    assert sends(c) == 2
    c.new_version(12, share=1)  # lower version after a restart
    assert sends(c) == 1


def test_negative_ahead_is_refused() -> None:
    with pytest.raises(ValueError, match="ahead"):
        ChunkCredit(ahead=-1)
