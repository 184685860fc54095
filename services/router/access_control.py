"""What each role may do on the router: Zenoh's ``access_control`` section, derived from the
channel table (``common/channels.py``): a channel's sender may send on its key and its
receivers may hear it, and nothing else is allowed.

A client's role is its certificate's common name (``common/credentials.py``); anything the
table does not allow is denied. An actor identity (common name ``actor.<id>``) gets the
actor rows with ``<id>`` for ``*`` in its own keys (``OWN``): it may put rollouts and
outcomes and declare a token for its own actor id only. The shared actor identity (common
name ``actor``, only where the credentials allow it) gets the rows as they are, wildcards
included. Ingress rows are what a role may send (puts, queries,
replies, declarations of subscribers, queryables and liveliness tokens); egress rows are
what the router may deliver to it. Keys are relative to ``cts/<run>/`` (any run).

    actor       puts rollout chunks and outcomes, declares its liveliness token, asks for
                the config, the latest weights and slots, hears weights and the
                learner's and curriculum service's tokens (not other actors')
    learner     puts weights and progress, answers config and weights queries, hears
                rollouts, curriculum summaries and every token
    curriculum  puts summaries, answers slot and state queries, hears outcomes, asks the
                learner for its config, hears every token
    observer    reads: progress, summaries, weights, the config and the curriculum state

No role may put on another role's keys, answer another role's queries or declare another
role's token; an actor cannot pass as another actor's session either, because it never
sees other actors' tokens (the session id is part of the token key) and the learner and
the curriculum service refuse what no live token backs. A key with a wildcard that the
router lets through (a token ``alive/actor/<id>/*`` of an identity's own id) is refused by
the services (``wildcard_key``).
"""

from __future__ import annotations

from common import channels
from common.credentials import ACTOR_CN, ROLES, ActorAccess

PUT, SUB, QUERY, QUERYABLE, REPLY = (
    "put", "declare_subscriber", "query", "declare_queryable", "reply",
)  # fmt: skip
TOKEN, LIVELINESS_SUB, LIVELINESS_QUERY = (
    "liveliness_token", "declare_liveliness_subscriber", "liveliness_query",
)  # fmt: skip

Rows = list[tuple[str, list[str], list[str]]]  # (flow, messages, keys under cts/<run>/)

# What the sender and the receivers of a channel send (ingress) and hear (egress), by how
# the channel travels: (sender ingress, sender egress, receiver ingress, receiver egress).
_BY_HOW = {
    channels.PUT: ([PUT], [SUB], [SUB], [PUT]),
    channels.REPLY: ([QUERYABLE, REPLY], [QUERY], [QUERY], [REPLY, QUERYABLE]),
    channels.QUERY: ([QUERY], [REPLY, QUERYABLE], [QUERYABLE, REPLY], [QUERY]),
}


def permissions() -> dict[tuple[str, str, str, str], None]:
    """Every (role, flow, message, key) the channel table allows, in the table's order. A
    role that watches every token watches ``alive/**``."""
    out: dict[tuple[str, str, str, str], None] = {}

    def allow(role: str, flow: str, messages: list[str], key: str) -> None:
        out.update(dict.fromkeys((role, flow, m, key) for m in messages))

    for c in channels.CHANNELS:
        send_in, send_out, recv_in, recv_out = _BY_HOW[c.how]
        allow(c.sender, "ingress", send_in, c.key)
        allow(c.sender, "egress", send_out, c.key)
        for role in c.receivers:
            allow(role, "ingress", recv_in, c.key)
            allow(role, "egress", recv_out, c.key)
    for role in channels.ROLES:
        watched = [t.key for t in channels.TOKENS if role in t.watchers]
        if len(watched) == len(channels.TOKENS):
            watched = ["alive/**"]
        for key in watched:
            allow(role, "ingress", [LIVELINESS_SUB, LIVELINESS_QUERY], key)
            allow(role, "egress", [TOKEN], key)
    for t in channels.TOKENS:
        allow(t.owner, "ingress", [TOKEN], t.key)
    return out


def role_rows(role: str) -> Rows:
    """The rules of ``role``: one row per flow and set of messages, with its keys."""
    grouped: dict[tuple[str, tuple[str, ...]], list[str]] = {}
    by_key: dict[tuple[str, str], list[str]] = {}
    for r, flow, message, key in permissions():
        if r == role:
            by_key.setdefault((flow, key), []).append(message)
    for (flow, key), messages in by_key.items():
        grouped.setdefault((flow, tuple(sorted(messages))), []).append(key)
    return [(flow, list(messages), keys) for (flow, messages), keys in grouped.items()]


RULES: dict[str, Rows] = {role: role_rows(role) for role in channels.ROLES}
OWN = channels.own_keys()  # an actor identity's own keys: * -> its id
assert set(RULES) == set(ROLES), "every role of common/credentials.py has its rules"


def access_control(access: ActorAccess) -> dict:
    """Zenoh's ``access_control`` config: deny by default, ``RULES`` per certificate name;
    the actor rows once for each valid actor identity of ``access`` and, if it allows
    one, for the shared actor identity."""
    rules, subjects, policies = [], [], []

    def policy(name: str, common_name: str, rows: Rows):
        ids = []
        for i, (flow, messages, keys) in enumerate(rows):
            ids.append(f"{name}-{i}")
            rules.append({
                "id": ids[-1],
                "messages": messages,
                "flows": [flow],
                "permission": "allow",
                "key_exprs": [f"cts/*/{k}" for k in keys],
            })  # fmt: skip
        subjects.append({"id": name, "cert_common_names": [common_name]})
        policies.append({"id": name, "rules": ids, "subjects": [name]})

    for role, rows in RULES.items():
        if role != "actor":
            policy(role, role, rows)
    if access.shared:
        policy("actor", "actor", RULES["actor"])
    for actor in access.valid:
        policy(ACTOR_CN + actor, ACTOR_CN + actor, own_rows(actor))
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def own_rows(actor: str) -> Rows:
    """The actor rows for the identity of ``actor``: its own id in place of the wildcard
    in the ``OWN`` keys of its ingress rows."""

    def own(key: str) -> str:
        return key.replace("/*", f"/{actor}", 1) if key in OWN else key

    return [
        (flow, messages, [own(k) for k in keys] if flow == "ingress" else keys)
        for flow, messages, keys in RULES["actor"]
    ]
