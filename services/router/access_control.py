"""What each role may do on the router: Zenoh's ``access_control`` section, from one table.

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

from common.credentials import ACTOR_CN, ROLES, ActorAccess

PUT, SUB, QUERY, QUERYABLE, REPLY = (
    "put", "declare_subscriber", "query", "declare_queryable", "reply",
)  # fmt: skip
TOKEN, LIVELINESS_SUB, LIVELINESS_QUERY = (
    "liveliness_token", "declare_liveliness_subscriber", "liveliness_query",
)  # fmt: skip
SERVICES = ["alive/learner/*", "alive/curriculum/*"]
OWN = ("rollout/*", "outcomes/*", "alive/actor/*/*")  # an actor identity's own keys: * -> id

# role -> (flow, messages, keys under cts/<run>/)
RULES: dict[str, list[tuple[str, list[str], list[str]]]] = {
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
assert set(RULES) == set(ROLES), "every role of common/credentials.py has its rules"


def access_control(access: ActorAccess) -> dict:
    """Zenoh's ``access_control`` config: deny by default, ``RULES`` per certificate name;
    the actor rows once for each valid actor identity of ``access`` and, if it allows
    one, for the shared actor identity."""
    rules, subjects, policies = [], [], []

    def policy(name: str, common_name: str, rows: list[tuple[str, list[str], list[str]]]):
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


def own_rows(actor: str) -> list[tuple[str, list[str], list[str]]]:
    """The actor rows for the identity of ``actor``: its own id in place of the wildcard
    in the ``OWN`` keys of its ingress rows."""

    def own(key: str) -> str:
        return key.replace("/*", f"/{actor}", 1) if key in OWN else key

    return [
        (flow, messages, [own(k) for k in keys] if flow == "ingress" else keys)
        for flow, messages, keys in RULES["actor"]
    ]
