"""The channel table: the docs show it as it is, the keys come from it, and each row's
message goes through ``encode`` and ``decode`` under that row only."""

from __future__ import annotations

from pathlib import Path

import pytest

from common import channels
from common.keys import Keys
from common.messages import AssignRequest, ConfigReply
from common.wire import DecodeError, decode, encode

DOCS = Path(__file__).resolve().parents[1] / "docs" / "architecture.md"


def test_the_docs_show_the_channel_table_as_the_code_has_it() -> None:
    text = DOCS.read_text()
    start = text.index("<!-- channels -->\n") + len("<!-- channels -->\n")
    shown = text[start : text.index("<!-- /channels -->")]
    assert shown == channels.markdown_table(), "paste python -m common.channels between the marks"


def test_every_message_model_has_one_kind_and_every_kind_one_model() -> None:
    kinds = {}
    for c in channels.CHANNELS:
        assert kinds.setdefault(c.kind, c.model) is c.model, c.kind
    assert len(set(kinds.values())) == len(kinds)


def test_the_keys_are_the_channel_table_s() -> None:
    keys = Keys("r")
    assert keys.rollout("a-1") == "cts/r/rollout/a-1"
    assert keys.outcome("a-1") == "cts/r/outcomes/a-1"
    assert keys.rollouts == "cts/r/" + channels.ROLLOUT.key
    assert keys.assign == "cts/r/" + channels.ASSIGNMENTS.key == "cts/r/curriculum/assign"
    assert keys.actors_alive == "cts/r/" + channels.ACTOR_TOKEN.key
    assert keys.alive("actor", "a-1", "0" * 16) == "cts/r/alive/actor/a-1/" + "0" * 16
    with pytest.raises(ValueError, match="actor id 'a/b'"):
        keys.rollout("a/b")
    with pytest.raises(ValueError, match="run name"):
        Keys("r/x")


def test_a_message_decodes_under_its_own_row_and_no_other() -> None:
    msg = AssignRequest(actor="a", session="0" * 16, num_slots=4)
    payload = encode(channels.ASSIGN_REQUEST, msg)
    header, arrays = decode(payload, channels.ASSIGN_REQUEST, 1 << 20)
    assert header == msg and arrays == {}
    for other in channels.CHANNELS:
        if other.kind != channels.ASSIGN_REQUEST.kind:
            with pytest.raises(DecodeError):
                decode(payload, other, 1 << 20)
    with pytest.raises(TypeError, match="AssignRequest header, got ConfigReply"):
        encode(channels.ASSIGN_REQUEST, ConfigReply(config={}))


def test_a_row_s_size_limit_holds_below_the_callers() -> None:
    big = encode(channels.CONFIG, ConfigReply(config={"x": "y" * 4000}))
    assert decode(big, channels.CONFIG, 1 << 30)[0].config["x"] == "y" * 4000
    request = AssignRequest(actor="a" * 64, session="0" * 16, num_slots=1)
    padded = encode(channels.ASSIGN_REQUEST, request) + b"\x00" * (1 << 12)
    with pytest.raises(DecodeError) as err:
        decode(padded, channels.ASSIGN_REQUEST, 1 << 30)
    assert err.value.reason == "too_large"
