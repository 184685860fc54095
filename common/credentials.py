"""A cluster's credentials: a certificate authority and TLS identities.

``python -m common.credentials DIR [--host NAME ...] [--actors N]`` writes, in ``DIR``::

    ca.pem  ca.key               the cluster's CA (keep ca.key off the cluster's machines)
    router.pem  router.key       the router's server certificate (its names: --host)
    learner.pem  learner.key     one client identity per service role: the certificate's
    curriculum.pem ...           common name is the role, which the router's access
    observer.pem  observer.key   control reads (observer: read-only, for consoles,
                                 dashboards and evaluation)
    actors/<name>/               one identity per actor: ca.pem, actor.pem, actor.key (all
                                 an actor machine needs); the certificate's common name
                                 ``actor.<name>`` binds it to actor id <name>
    access/actors.json           the actor identities issued and revoked, which the router
                                 reads (and reloads when the file changes)

``add-actor DIR NAME ...`` issues more actor identities, ``revoke DIR NAME ...`` revokes
some and ``list DIR`` shows them; the router takes each change within seconds, without a
restart of any service. ``--shared-actor`` also writes one identity that every actor may
share (``actor.pem``, ``actor-bundle/``), for a trusted single machine only: whoever holds
it can speak for any actor id that is not live.

Every link to the router is TLS with client certificates (mutual TLS): the router accepts
only clients whose certificate this CA signed, and grants each the operations of its role
(``services/router/access_control.py``); an actor identity gets its own actor id's keys
only. Keys are ECDSA P-256 (``cryptography``), written owner-readable only.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime
import fcntl
import ipaddress
import json
import os
import shutil
import socket
import sys
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from common.atomic_file import write_atomic
from common.ids import is_id

SERVICE_ROLES = ("learner", "curriculum", "observer")  # one client identity each
ROLES = (*SERVICE_ROLES, "actor")  # "actor": the shared actor identity (--shared-actor)
ROUTER = "router"
ACTOR_BUNDLE = "actor-bundle"  # the shared actor identity, as a machine needs it
ACTORS = "actors"  # one folder per actor identity
ACCESS = Path("access") / "actors.json"  # the router's list of actor identities
ACTOR_CN = "actor."  # an actor identity's common name: actor.<actor id>
DEFAULT_HOSTS = ("localhost", "127.0.0.1", "router")  # "router": compose's service name
VALID_DAYS = 365


class CredentialsError(ValueError):
    """A credentials folder lacks a file a role needs, or a file is not what it should be."""


@dataclass(frozen=True)
class Credentials:
    """One role's files: the CA that signs the cluster, and the role's certificate and key."""

    role: str
    ca: Path
    cert: Path
    key: Path

    @classmethod
    def load(cls, folder: str | Path, role: str) -> Credentials:
        """The files of ``role`` in ``folder``; raises ``CredentialsError`` naming what is
        missing."""
        folder = Path(folder)
        creds = cls(role, folder / "ca.pem", folder / f"{role}.pem", folder / f"{role}.key")
        missing = [p.name for p in (creds.ca, creds.cert, creds.key) if not p.is_file()]
        if missing:
            raise CredentialsError(
                f"credentials folder {folder} has no {', '.join(missing)} for role {role!r} "
                "(make one with: python -m common.credentials DIR)"
            )
        return creds


@dataclass
class ActorAccess:
    """What the router grants actors: the identities issued (actor ids, in order), those
    revoked, and whether the shared identity (common name ``actor``) is valid."""

    issued: list[str] = field(default_factory=list)
    revoked: list[str] = field(default_factory=list)
    shared: bool = False

    @property
    def valid(self) -> list[str]:
        """The actor ids whose identity the router takes."""
        return [n for n in self.issued if n not in self.revoked]


def read_access(folder: str | Path) -> ActorAccess:
    """The ``access/actors.json`` of a credentials folder. A folder without one was made
    before per-actor identities: its shared actor identity stays valid. Raises
    ``CredentialsError`` on a file that is not such a list."""
    path = Path(folder) / ACCESS
    if not path.is_file():
        return ActorAccess(shared=(Path(folder) / "actor.pem").is_file())
    try:
        data = json.loads(path.read_text())
        access = ActorAccess(list(data["issued"]), list(data["revoked"]), bool(data["shared"]))
    except OSError as err:
        raise CredentialsError(f"{path}: cannot be read ({err})") from None
    except (ValueError, KeyError, TypeError) as err:
        raise CredentialsError(f"{path}: not a list of actor identities ({err!r})") from None
    bad = [n for n in (*access.issued, *access.revoked) if not is_id(n)]
    if bad:
        raise CredentialsError(f"{path}: {bad[:3]} are not actor ids")
    return access


def _write_access(folder: Path, access: ActorAccess) -> None:
    """Replace the access list atomically (a reader sees the old one or the new one),
    readable by all: it holds names, no secret, and the router may run as another user."""
    data = {"issued": access.issued, "revoked": access.revoked, "shared": access.shared}
    text = (json.dumps(data, indent=1) + "\n").encode()

    def write(f) -> None:
        f.write(text)
        os.fchmod(f.fileno(), 0o644)

    write_atomic(folder / ACCESS, write)


@contextlib.contextmanager
def _access_locked(folder: Path) -> Iterator[None]:
    """Hold the credentials folder's lock while its access list is read and rewritten, so
    that two changes at once (two jobs issuing identities, an add beside a revoke) cannot
    undo each other."""
    (folder / ACCESS).parent.mkdir(parents=True, exist_ok=True)
    with open(folder / ACCESS.parent / ".lock", "ab") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        yield


def actor_name(cert_path: str | Path) -> str | None:
    """The actor id an actor certificate is bound to (common name ``actor.<id>``), or None
    for the shared actor identity (common name ``actor``)."""
    cert = x509.load_pem_x509_certificate(Path(cert_path).read_bytes())
    names = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    cn = str(names[0].value) if names else ""
    if cn == "actor":
        return None
    if not (cn.startswith(ACTOR_CN) and is_id(cn[len(ACTOR_CN) :])):
        raise CredentialsError(f"{cert_path}: common name {cn!r} is not an actor identity")
    return cn[len(ACTOR_CN) :]


@dataclass
class ActorIdentity:
    """An actor's credentials and the actor id they speak for; ``hold`` keeps the claim on
    an identity taken from a folder of identities (released when the process ends)."""

    credentials: Credentials
    actor: str
    hold: object = None


def actor_identity(folder: str | Path, actor: str | None) -> ActorIdentity:
    """The identity an actor process uses, from ``folder``:

    - a folder of identities (``actors/``, or a credentials folder that has one): the one
      of ``actor``, else the first one that no other process on this machine holds (each
      holds its identity's ``actor.pem`` locked while it runs);
    - else one identity (``actor.pem``: an ``actors/<name>`` folder, or the shared
      ``actor-bundle``): a bound identity speaks for its own actor id only, which ``actor``
      (if given) must be; the shared one for ``actor``, which must then be given.

    Raises ``CredentialsError`` naming what is missing or does not match."""
    folder = Path(folder)
    pool = folder / ACTORS if (folder / ACTORS).is_dir() else folder
    names = sorted(p.parent.name for p in pool.glob("*/actor.pem") if p.parent.name != ACTOR_BUNDLE)
    if names and (actor is None or actor in names):
        for name in [actor] if actor else names:
            hold = _claim(pool / name / "actor.pem")
            if hold is not None:
                creds = Credentials.load(pool / name, "actor")
                return ActorIdentity(creds, actor_name(creds.cert) or name, hold)
        raise CredentialsError(
            f"actor identity {actor!r} in {pool} is in use by another process" if actor else
            f"all {len(names)} actor identities in {pool} are in use by other processes (add "
            "one with: python -m common.credentials add-actor DIR NAME)"
        )  # fmt: skip
    if not (folder / "actor.pem").is_file():
        raise CredentialsError(
            f"{folder} holds no actor identity"
            + (f" for actor {actor!r}" if actor else "")
            + " (make one with: python -m common.credentials add-actor DIR NAME)"
        )
    creds = Credentials.load(folder, "actor")
    bound = actor_name(creds.cert)
    if bound is None:
        if actor is None:
            raise CredentialsError(f"{folder}: the shared actor identity needs an actor id")
        return ActorIdentity(creds, actor)
    if actor is not None and actor != bound:
        raise CredentialsError(
            f"{folder}: this identity is actor {bound!r}'s, not {actor!r} (leave the actor id "
            "out, or use that id's identity)"
        )
    return ActorIdentity(creds, bound)


def _claim(path: Path) -> object | None:
    """An open file of ``path`` locked for this process (None: another process holds it)."""
    f = open(path, "rb")  # held open (and locked) for the process' life
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.close()
        return None
    return f


# ---------------------------------------------------------------------- making them
def _name(common_name: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)])


def _write_key(key: ec.EllipticCurvePrivateKey, path: Path) -> None:
    data = key.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),
    )
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    os.fchmod(fd, 0o600)  # also where an earlier file was readable by others
    with os.fdopen(fd, "wb") as f:
        f.write(data)


def _write_cert(cert: x509.Certificate, path: Path) -> None:
    path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))


def _san(hosts: list[str]) -> x509.SubjectAlternativeName:
    names: list[x509.GeneralName] = []
    for h in hosts:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            names.append(x509.DNSName(h))
    return x509.SubjectAlternativeName(names)


def _issue(
    ca_key: ec.EllipticCurvePrivateKey,
    ca: x509.Certificate,
    common_name: str,
    hosts: list[str],
    days: int,
) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    key = ec.generate_private_key(ec.SECP256R1())
    now = datetime.datetime.now(datetime.timezone.utc)
    server = common_name == ROUTER
    usage = [ExtendedKeyUsageOID.SERVER_AUTH if server else ExtendedKeyUsageOID.CLIENT_AUTH]
    cert = (
        x509.CertificateBuilder()
        .subject_name(_name(common_name))
        .issuer_name(ca.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(_san(hosts), critical=False)
        .add_extension(x509.ExtendedKeyUsage(usage), critical=False)
        .add_extension(
            x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False
        )
        .sign(ca_key, hashes.SHA256())
    )
    return key, cert


def _make_ca(days: int) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    key = ec.generate_private_key(ec.SECP256R1())
    now = datetime.datetime.now(datetime.timezone.utc)
    usage = x509.KeyUsage(
        digital_signature=True, key_cert_sign=True, crl_sign=True, content_commitment=False,
        key_encipherment=False, data_encipherment=False, key_agreement=False,
        encipher_only=False, decipher_only=False,
    )  # fmt: skip
    cert = (
        x509.CertificateBuilder()
        .subject_name(_name("cts-moe cluster CA"))
        .issuer_name(_name("cts-moe cluster CA"))
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(usage, critical=True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )
    return key, cert


def make_credentials(
    folder: str | Path,
    hosts: list[str] | None = None,
    days: int = VALID_DAYS,
    actors: list[str] | tuple[str, ...] = (),
    shared_actor: bool = False,
) -> Path:
    """Write a new CA, the router's certificate (valid for ``hosts`` as well as
    ``DEFAULT_HOSTS``), one identity per service role and one per actor id of ``actors``
    into ``folder`` (made if missing; files of an earlier set are replaced, its actor
    identities dropped); ``shared_actor`` also writes the identity every actor may share
    (see the module docstring). Returns the folder."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    names = list(dict.fromkeys([*DEFAULT_HOSTS, *(hosts or [])]))
    ca_key, ca = _make_ca(days)
    _write_key(ca_key, folder / "ca.key")
    _write_cert(ca, folder / "ca.pem")
    for role in (ROUTER, *SERVICE_ROLES, *(["actor"] if shared_actor else [])):
        key, cert = _issue(ca_key, ca, role, names if role == ROUTER else [role], days)
        _write_key(key, folder / f"{role}.key")
        _write_cert(cert, folder / f"{role}.pem")
    for stale in (folder / ACTORS, *([] if shared_actor else [folder / ACTOR_BUNDLE])):
        shutil.rmtree(stale, ignore_errors=True)
    if not shared_actor:
        for name in ("actor.pem", "actor.key"):
            (folder / name).unlink(missing_ok=True)
    else:
        bundle = folder / ACTOR_BUNDLE
        bundle.mkdir(exist_ok=True)
        for name in ("ca.pem", "actor.pem", "actor.key"):
            shutil.copy2(folder / name, bundle / name)
        os.chmod(bundle / "actor.key", 0o600)
    _write_access(folder, ActorAccess(shared=shared_actor))
    if actors:
        add_actors(folder, list(actors), days)
    return folder


def add_actors(folder: str | Path, names: list[str], days: int = VALID_DAYS) -> list[Path]:
    """Issue an identity for each actor id of ``names`` from the folder's CA (``ca.key``),
    each in ``actors/<name>/`` with the CA's certificate, and list them for the router;
    returns their folders. Refuses ids already issued (revoked ones included: a revoked
    certificate names its id for as long as it is valid) with ``CredentialsError``."""
    folder = Path(folder)
    with _access_locked(folder):
        return _add_actors(folder, names, days)


def _add_actors(folder: Path, names: list[str], days: int) -> list[Path]:
    access = read_access(folder)
    bad = [n for n in names if not is_id(n)]
    taken = [n for n in names if n in access.issued]
    if bad or taken or len(set(names)) != len(names):
        raise CredentialsError(
            f"actor ids {bad} are not 1 to 64 letters, digits, '_' or '-'" if bad else
            f"actor ids {taken} have identities already (revoked ones stay taken)" if taken
            else "an actor id is named twice"
        )  # fmt: skip
    ca_key, ca = _load_ca(folder)
    made = []
    for name in names:
        out = folder / ACTORS / name
        out.mkdir(parents=True, exist_ok=True)
        key, cert = _issue(ca_key, ca, ACTOR_CN + name, [name], days)
        _write_key(key, out / "actor.key")
        _write_cert(cert, out / "actor.pem")
        shutil.copy2(folder / "ca.pem", out / "ca.pem")
        made.append(out)
    access.issued += names
    _write_access(folder, access)
    return made


def ensure_actors(folder: str | Path, names: list[str], days: int = VALID_DAYS) -> list[str]:
    """Issue the identities of ``names`` that the folder lacks (``add_actors``, one write of
    the access list for all); returns the ids issued now. A revoked id raises
    ``CredentialsError``."""
    folder = Path(folder)
    with _access_locked(folder):
        access = read_access(folder)
        revoked = [n for n in names if n in access.revoked]
        if revoked:
            raise CredentialsError(f"actor ids {revoked} were revoked: name the actors otherwise")
        missing = [n for n in names if n not in access.issued]
        if missing:
            _add_actors(folder, missing, days)
        return missing


def revoke_actors(folder: str | Path, names: list[str]) -> None:
    """Revoke the identities of ``names``: the router denies them everything from its next
    reload (seconds), and their files are deleted. The ids stay taken."""
    folder = Path(folder)
    with _access_locked(folder):
        access = read_access(folder)
        unknown = [n for n in names if n not in access.issued]
        if unknown:
            raise CredentialsError(f"no actor identity was issued for {unknown}")
        access.revoked += [n for n in names if n not in access.revoked]
        _write_access(folder, access)
    for name in names:
        shutil.rmtree(folder / ACTORS / name, ignore_errors=True)


def _load_ca(folder: Path) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    if not (folder / "ca.key").is_file():
        raise CredentialsError(f"{folder} has no ca.key to issue identities with")
    ca_key = serialization.load_pem_private_key((folder / "ca.key").read_bytes(), None)
    return ca_key, x509.load_pem_x509_certificate((folder / "ca.pem").read_bytes())


def router_hosts(folder: str | Path) -> list[str]:
    """The names and addresses the router's certificate in ``folder`` is valid for."""
    cert = x509.load_pem_x509_certificate((Path(folder) / f"{ROUTER}.pem").read_bytes())
    san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    return [str(v) for v in (*san.get_values_for_type(x509.DNSName),
                             *san.get_values_for_type(x509.IPAddress))]  # fmt: skip


def add_router_hosts(folder: str | Path, hosts: list[str], days: int = VALID_DAYS) -> bool:
    """Make the router's certificate in ``folder`` valid for ``hosts`` too, issuing a new
    one from the folder's CA (``ca.key``) when it is not yet; every other identity stays.
    Returns whether it issued one. The key and the certificate are written one after the
    other: a crash between the two leaves a pair that does not match, which the next call
    replaces (the certificate then lacks ``hosts``)."""
    folder = Path(folder)
    have = router_hosts(folder)
    if all(h in have for h in hosts):
        return False
    if not (folder / "ca.key").is_file():
        raise CredentialsError(
            f"the router's certificate in {folder} is not valid for {', '.join(hosts)}, and "
            "there is no ca.key to issue one that is"
        )
    ca_key, ca = _load_ca(folder)
    key, cert = _issue(ca_key, ca, ROUTER, list(dict.fromkeys([*have, *hosts])), days)
    _write_key(key, folder / f"{ROUTER}.key")
    _write_cert(cert, folder / f"{ROUTER}.pem")
    return True


def has_credentials(folder: str | Path) -> bool:
    """Whether ``folder`` holds a complete set (the CA, the router and every service role)."""
    folder = Path(folder)
    stems = ["ca", ROUTER, *SERVICE_ROLES]
    return all((folder / f"{s}.pem").is_file() and (folder / f"{s}.key").is_file() for s in stems)


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] in ("add-actor", "revoke", "list"):
        _manage(argv)
        return
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folder", type=Path, help="where to write them")
    parser.add_argument(
        "--host",
        action="append",
        default=[],
        help="a name or address actors use to reach the router (repeat; localhost, "
        "127.0.0.1, 'router' and this machine's name are always included)",
    )
    parser.add_argument("--days", type=int, default=VALID_DAYS, help="validity (default 365)")
    parser.add_argument(
        "--actors", type=int, default=0, help="actor identities actor-0 ... actor-<N-1>"
    )
    parser.add_argument(
        "--shared-actor",
        action="store_true",
        help="also one actor identity that every actor may share (actor-bundle/): for a "
        "trusted single machine only, as whoever holds it can speak for any actor id that "
        "is not live, lease slots under it and put on any actor's keys",
    )
    parser.add_argument("--force", action="store_true", help="replace an existing set")
    args = parser.parse_args(argv)
    if has_credentials(args.folder) and not args.force:
        parser.error(f"{args.folder} already holds credentials (--force replaces them)")
    if args.days < 1:
        parser.error("--days must be at least 1")
    names = [f"actor-{i}" for i in range(args.actors)]
    make_credentials(args.folder, [socket.gethostname(), *args.host], args.days, names,
                     args.shared_actor)  # fmt: skip
    print(
        f"wrote the CA, the router's certificate, the identities {', '.join(SERVICE_ROLES)}"
        f"{', actor (shared)' if args.shared_actor else ''} and {len(names)} actor "
        f"identities to {args.folder}; give each actor machine one folder of "
        f"{args.folder / ACTORS} and keep ca.key off the cluster"
    )


def _manage(argv: list[str]) -> None:
    """``add-actor DIR NAME ...``, ``revoke DIR NAME ...``, ``list DIR``."""
    parser = argparse.ArgumentParser(prog="python -m common.credentials " + argv[0])
    parser.add_argument("folder", type=Path, help="the credentials folder (with ca.key)")
    if argv[0] != "list":
        parser.add_argument("names", nargs="+", help="actor ids")
    if argv[0] == "add-actor":
        parser.add_argument("--days", type=int, default=VALID_DAYS)
    args = parser.parse_args(argv[1:])
    try:
        if argv[0] == "add-actor":
            for out in add_actors(args.folder, args.names, args.days):
                print(f"actor identity {out.name}: {out} (give this folder to its machine)")
        elif argv[0] == "revoke":
            revoke_actors(args.folder, args.names)
            print(f"revoked {', '.join(args.names)}: the router denies them within seconds")
        else:
            access = read_access(args.folder)
            for name in access.issued:
                print(f"{name}\t{'revoked' if name in access.revoked else 'valid'}")
            print(f"shared actor identity: {'valid' if access.shared else 'none'}")
    except CredentialsError as err:
        sys.exit(f"credentials: {err}")


if __name__ == "__main__":
    main()
