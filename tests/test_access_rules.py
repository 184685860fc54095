"""The router's access rules, derived from the channel table, against the rules as they were
written by hand before it (``HAND_WRITTEN``), entry by entry: a changed channel row that
widens or narrows what a role may do shows up here as the entries it adds or removes."""

from __future__ import annotations

import pytest

from common import channels
from services.router import access_control as acl

# Zenoh's names for what a rule allows, written out here, not taken from the code under test
PUT, SUB, QUERY, QUERYABLE, REPLY = (
    "put", "declare_subscriber", "query", "declare_queryable", "reply",
)  # fmt: skip
TOKEN, LIVELINESS_SUB, LIVELINESS_QUERY = (
    "liveliness_token", "declare_liveliness_subscriber", "liveliness_query",
)  # fmt: skip

SERVICES = ["alive/learner/*", "alive/curriculum/*"]
HAND_WRITTEN_OWN = ("rollout/*", "outcomes/*", "alive/actor/*/*")
HAND_WRITTEN = {
    "actor": [
        ("ingress", [PUT], ["rollout/*", "outcomes/*"]),
        ("ingress", [TOKEN], ["alive/actor/*/*"]),
        ("ingress", [QUERY], ["config", "weights/latest", "curriculum/assign"]),
        ("ingress", [SUB], ["weights"]),
        ("ingress", [LIVELINESS_SUB, LIVELINESS_QUERY], SERVICES),
        ("egress", [PUT], ["weights"]),
        ("egress", [REPLY], ["config", "weights/latest", "curriculum/assign"]),
        ("egress", [QUERYABLE], ["config", "weights/latest", "curriculum/assign"]),
        ("egress", [SUB], ["rollout/*", "outcomes/*"]),
        ("egress", [TOKEN], SERVICES),
    ],
    "learner": [
        ("ingress", [PUT], ["weights", "progress"]),
        ("ingress", [QUERYABLE, REPLY], ["config", "weights/latest"]),
        ("ingress", [SUB], ["rollout/*", "curriculum/summary"]),
        ("ingress", [TOKEN], ["alive/learner/*"]),
        ("ingress", [LIVELINESS_SUB, LIVELINESS_QUERY], ["alive/**"]),
        ("egress", [PUT], ["rollout/*", "curriculum/summary"]),
        ("egress", [QUERY], ["config", "weights/latest"]),
        ("egress", [SUB], ["weights", "progress"]),
        ("egress", [TOKEN], ["alive/**"]),
    ],
    "curriculum": [
        ("ingress", [PUT], ["curriculum/summary"]),
        ("ingress", [QUERYABLE, REPLY], ["curriculum/assign", "curriculum/state"]),
        ("ingress", [SUB], ["outcomes/*"]),
        ("ingress", [QUERY], ["config"]),
        ("ingress", [TOKEN], ["alive/curriculum/*"]),
        ("ingress", [LIVELINESS_SUB, LIVELINESS_QUERY], ["alive/**"]),
        ("egress", [PUT], ["outcomes/*"]),
        ("egress", [QUERY], ["curriculum/assign", "curriculum/state"]),
        ("egress", [REPLY, QUERYABLE], ["config"]),
        ("egress", [SUB], ["curriculum/summary"]),
        ("egress", [TOKEN], ["alive/**"]),
    ],
    "observer": [
        ("ingress", [SUB], ["progress", "curriculum/summary", "weights"]),
        ("ingress", [QUERY], ["config", "weights/latest", "curriculum/state"]),
        ("ingress", [LIVELINESS_SUB, LIVELINESS_QUERY], ["alive/**"]),
        ("egress", [PUT], ["progress", "curriculum/summary", "weights"]),
        ("egress", [REPLY, QUERYABLE], ["config", "weights/latest", "curriculum/state"]),
        ("egress", [TOKEN], ["alive/**"]),
    ],
}


def entries(role: str, rows: list[tuple[str, list[str], list[str]]]) -> set[tuple[str, ...]]:
    return {(role, flow, m, k) for flow, messages, keys in rows for m in messages for k in keys}


@pytest.mark.parametrize("role", sorted(HAND_WRITTEN))
def test_each_role_may_do_exactly_what_the_hand_written_rules_allowed(role: str) -> None:
    derived = entries(role, acl.RULES[role])
    written = entries(role, HAND_WRITTEN[role])
    assert sorted(derived - written) == [] and sorted(written - derived) == []
    assert {e for e in acl.permissions() if e[0] == role} == derived


def test_an_actor_identity_owns_the_same_keys_as_before() -> None:
    assert set(acl.OWN) == set(HAND_WRITTEN_OWN)

    def own(key: str, actor: str) -> str:
        return key.replace("/*", f"/{actor}", 1) if key in HAND_WRITTEN_OWN else key

    written = [
        (flow, messages, [own(k, "a-1") for k in keys] if flow == "ingress" else keys)
        for flow, messages, keys in HAND_WRITTEN["actor"]
    ]
    assert entries("actor", acl.own_rows("a-1")) == entries("actor", written)


def test_a_receiver_added_to_a_channel_row_is_one_more_entry_per_flow(monkeypatch) -> None:
    """The derivation follows the table: the learner made a receiver of outcomes may
    subscribe to them and hear them, and nothing else changes."""
    before = set(acl.permissions())
    row = channels.OUTCOMES
    widened = type(row)(**{**row.__dict__, "receivers": (*row.receivers, "learner")})
    table = tuple(widened if c is row else c for c in channels.CHANNELS)
    monkeypatch.setattr(channels, "CHANNELS", table)
    added = set(acl.permissions()) - before
    assert added == {
        ("learner", "ingress", SUB, "outcomes/*"),
        ("learner", "egress", PUT, "outcomes/*"),
    }
    assert before - set(acl.permissions()) == set()
