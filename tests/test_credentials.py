"""Actor identities: issued, claimed, bound to their actor id, revoked, and what the
router's access control makes of them (files only; the TLS router itself is
``tests/test_security.py``'s)."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

from common.credentials import (
    ACCESS,
    CredentialsError,
    actor_identity,
    actor_name,
    add_actors,
    ensure_actors,
    has_credentials,
    main,
    make_credentials,
    read_access,
    revoke_actors,
)
from services.router.access_control import access_control


@pytest.fixture(scope="module")
def creds(tmp_path_factory) -> Path:
    return make_credentials(tmp_path_factory.mktemp("c") / "credentials", actors=["a", "b"])


def test_each_actor_identity_is_bound_to_its_actor_id(creds: Path) -> None:
    assert has_credentials(creds)
    assert not (creds / "actor.pem").exists() and not (creds / "actor-bundle").exists()
    for name in ("a", "b"):
        folder = creds / "actors" / name
        assert sorted(p.name for p in folder.iterdir()) == ["actor.key", "actor.pem", "ca.pem"]
        assert actor_name(folder / "actor.pem") == name
        assert (folder / "actor.key").stat().st_mode & 0o077 == 0
    one = actor_identity(creds / "actors" / "b", None)
    assert one.actor == "b" and one.credentials.cert == creds / "actors" / "b" / "actor.pem"
    with pytest.raises(CredentialsError, match=r"actor 'b'.s, not 'a'"):
        actor_identity(creds / "actors" / "b", "a")
    with pytest.raises(CredentialsError, match=r"no identity for actor 'z'|holds no actor"):
        actor_identity(creds, "z")


def test_actors_on_one_machine_each_claim_a_free_identity(creds: Path) -> None:
    first = actor_identity(creds, None)
    assert first.actor == "a"
    code = (
        "import sys; from common.credentials import actor_identity as f; "
        f"print(f({str(creds)!r}, None).actor)"
    )
    other = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert other.stdout.strip() == "b", other.stderr  # "a" is held by this process
    second = actor_identity(creds, None)  # "a" is held (by this process), "b" is free
    with pytest.raises(CredentialsError, match=r"all 2 actor identities .* in use"):
        actor_identity(creds, None)
    with pytest.raises(CredentialsError, match=r"'a' .* in use"):
        actor_identity(creds, "a")
    del first, second  # the claims end with their files
    assert actor_identity(creds, "a").actor == "a"


def test_identities_are_added_once_and_revoked_for_good(tmp_path: Path) -> None:
    creds = make_credentials(tmp_path / "c", actors=["a"])
    stamp = (creds / ACCESS).stat().st_mtime_ns
    time.sleep(0.01)
    assert ensure_actors(creds, ["a", "b", "c"]) == ["b", "c"]
    assert (creds / ACCESS).stat().st_mtime_ns > stamp  # the router sees a change
    assert ensure_actors(creds, ["a", "b"]) == []
    with pytest.raises(CredentialsError, match="have identities already"):
        add_actors(creds, ["b"])
    with pytest.raises(CredentialsError, match="not 1 to 64"):
        add_actors(creds, ["no spaces"])
    revoke_actors(creds, ["b"])
    assert not (creds / "actors" / "b").exists()
    access = read_access(creds)
    assert access.issued == ["a", "b", "c"] and access.valid == ["a", "c"]
    with pytest.raises(CredentialsError, match="revoked"):
        ensure_actors(creds, ["b"])
    with pytest.raises(CredentialsError, match="no actor identity was issued"):
        revoke_actors(creds, ["zz"])
    (creds / ACCESS).write_text("{not json")
    with pytest.raises(CredentialsError, match="not a list of actor identities"):
        read_access(creds)


def test_the_shared_identity_is_made_only_on_request_and_needs_an_actor_id(
    tmp_path: Path, capsys
) -> None:
    main([str(tmp_path / "c"), "--actors", "2", "--shared-actor"])
    creds = tmp_path / "c"
    assert "actor (shared)" in capsys.readouterr().out
    assert read_access(creds).shared and read_access(creds).valid == ["actor-0", "actor-1"]
    assert actor_name(creds / "actor-bundle" / "actor.pem") is None
    with pytest.raises(CredentialsError, match="needs an actor id"):
        actor_identity(creds / "actor-bundle", None)
    assert actor_identity(creds / "actor-bundle", "anyone").actor == "anyone"
    assert actor_identity(creds, "anyone").actor == "anyone"  # no identity of its own
    main(["add-actor", str(creds), "x"])
    main(["revoke", str(creds), "actor-0"])
    main(["list", str(creds)])
    out = capsys.readouterr().out
    assert "actor-0\trevoked" in out and "x\tvalid" in out and "shared actor identity: valid" in out
    with pytest.raises(CredentialsError, match="holds no actor identity"):
        actor_identity(tmp_path / "legacy-less", None)
    alone = make_credentials(tmp_path / "shared-only", shared_actor=True)
    with pytest.raises(CredentialsError, match="needs an actor id"):  # never a pool member
        actor_identity(alone, None)
    legacy = make_credentials(tmp_path / "legacy", shared_actor=True)
    (legacy / ACCESS).unlink()  # a folder made before per-actor identities
    assert read_access(legacy).shared


def test_the_access_control_grants_each_identity_its_own_keys_only(tmp_path: Path) -> None:
    creds = make_credentials(tmp_path / "c", actors=["a", "b"])
    acl = access_control(read_access(creds))
    subjects = {s["id"]: s["cert_common_names"] for s in acl["subjects"]}
    assert subjects == {"learner": ["learner"], "curriculum": ["curriculum"],
                        "observer": ["observer"], "actor.a": ["actor.a"],
                        "actor.b": ["actor.b"]}  # fmt: skip
    rules = {r["id"]: r for r in acl["rules"]}
    policy = next(p for p in acl["policies"] if p["id"] == "actor.a")
    puts = [k for i in policy["rules"] for k in rules[i]["key_exprs"]
            if rules[i]["flows"] == ["ingress"] and rules[i]["messages"] == ["put"]]  # fmt: skip
    tokens = [
        k
        for i in policy["rules"]
        for k in rules[i]["key_exprs"]
        if rules[i]["messages"] == ["liveliness_token"] and rules[i]["flows"] == ["ingress"]
    ]
    assert puts == ["cts/*/rollout/a", "cts/*/outcomes/a"]
    assert tokens == ["cts/*/alive/actor/a/*"]
    everything = json.dumps(acl)
    assert '"actor"' not in everything  # no shared identity without --shared-actor
    revoke_actors(creds, ["b"])
    assert "actor.b" not in json.dumps(access_control(read_access(creds)))
