"""A cluster's credentials: a certificate authority and one TLS identity per role.

``python -m common.credentials DIR [--host NAME ...]`` writes, in ``DIR``::

    ca.pem  ca.key               the cluster's CA (keep ca.key off the cluster's machines)
    router.pem  router.key       the router's server certificate (its names: --host)
    learner.pem  learner.key     one client identity per role: the certificate's common
    curriculum.pem ...           name is the role, which the router's access control reads
    actor.pem  actor.key
    observer.pem  observer.key   read-only: the cluster console, dashboards, evaluation
    actor-bundle/                what a remote actor machine needs: ca.pem, actor.pem,
                                 actor.key

Every link to the router is TLS with client certificates (mutual TLS): the router accepts
only clients whose certificate this CA signed, and grants each the operations of its role
(``services/router/access_control.py``). Keys are ECDSA P-256 (``cryptography``), written
owner-readable only.
"""

from __future__ import annotations

import argparse
import datetime
import ipaddress
import os
import shutil
import socket
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

ROLES = ("learner", "curriculum", "actor", "observer")  # client identities
ROUTER = "router"
ACTOR_BUNDLE = "actor-bundle"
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
    folder: str | Path, hosts: list[str] | None = None, days: int = VALID_DAYS
) -> Path:
    """Write a new CA, the router's certificate (valid for ``hosts`` as well as
    ``DEFAULT_HOSTS``) and one identity per role into ``folder`` (made if missing; files of
    an earlier set are replaced); returns the folder."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    names = list(dict.fromkeys([*DEFAULT_HOSTS, *(hosts or [])]))
    ca_key, ca = _make_ca(days)
    _write_key(ca_key, folder / "ca.key")
    _write_cert(ca, folder / "ca.pem")
    for role in (ROUTER, *ROLES):
        key, cert = _issue(ca_key, ca, role, names if role == ROUTER else [role], days)
        _write_key(key, folder / f"{role}.key")
        _write_cert(cert, folder / f"{role}.pem")
    bundle = folder / ACTOR_BUNDLE
    bundle.mkdir(exist_ok=True)
    for name in ("ca.pem", "actor.pem", "actor.key"):
        shutil.copy2(folder / name, bundle / name)
    os.chmod(bundle / "actor.key", 0o600)
    return folder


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
    ca_key = serialization.load_pem_private_key((folder / "ca.key").read_bytes(), None)
    ca = x509.load_pem_x509_certificate((folder / "ca.pem").read_bytes())
    key, cert = _issue(ca_key, ca, ROUTER, list(dict.fromkeys([*have, *hosts])), days)
    _write_key(key, folder / f"{ROUTER}.key")
    _write_cert(cert, folder / f"{ROUTER}.pem")
    return True


def has_credentials(folder: str | Path) -> bool:
    """Whether ``folder`` holds a complete set (the CA, the router and every role)."""
    folder = Path(folder)
    stems = ["ca", ROUTER, *ROLES]
    return all((folder / f"{s}.pem").is_file() and (folder / f"{s}.key").is_file() for s in stems)


def main(argv: list[str] | None = None) -> None:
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
    parser.add_argument("--force", action="store_true", help="replace an existing set")
    args = parser.parse_args(argv)
    if has_credentials(args.folder) and not args.force:
        parser.error(f"{args.folder} already holds credentials (--force replaces them)")
    if args.days < 1:
        parser.error("--days must be at least 1")
    make_credentials(args.folder, [socket.gethostname(), *args.host], args.days)
    print(
        f"wrote the CA, the router's certificate and the identities {', '.join(ROLES)} to "
        f"{args.folder}; give remote actor machines {args.folder / ACTOR_BUNDLE} "
        "(ca.pem, actor.pem, actor.key) and keep ca.key off the cluster"
    )


if __name__ == "__main__":
    main()
