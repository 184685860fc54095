"""A Zenoh router (the zenoh library in router mode): ``python -m services.router``.

With credentials (``--credentials DIR``, env ``CTS_CREDENTIALS``; made by
``python -m common.credentials DIR``) it listens on TLS, accepts only clients whose
certificate the cluster's CA signed, and grants each role its operations
(``services/router/access_control.py``). It reads the actor identities that it grants
from the credentials folder's ``access/actors.json`` and checks that file every
``ACCESS_POLL_S``: when identities were added or revoked (``python -m common.credentials
add-actor`` / ``revoke``) it reopens its Zenoh session with the new access control, as
Zenoh cannot change it in a running session. Every client reconnects by itself within
about a second; no other service restarts. ``--insecure`` runs it on plain TCP with no
authentication at all, and says so in its log.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import zenoh

from common.cli import add_security_flags, credentials_from_args, env_default, setup_logging
from common.credentials import (
    ACCESS,
    ROUTER,
    ActorAccess,
    Credentials,
    CredentialsError,
    read_access,
)
from common.service import Service
from common.transport import DEFAULT_MAX_MESSAGE_BYTES, INSECURE_WARNING, router_config
from services.router.access_control import access_control

# the router carries every run's messages: room for the largest a run may send (the default
# ``cluster.max_message_bytes``), plus Zenoh's own framing
ROUTER_MAX_MESSAGE_BYTES = DEFAULT_MAX_MESSAGE_BYTES + 2**20
ACCESS_POLL_S = 1.0  # how often the router checks the credentials' list of actor identities


class Router(Service):
    """The cluster's Zenoh router: serves until SIGTERM or SIGINT."""

    def __init__(
        self,
        listen: str,
        credentials: Credentials | None,
        max_message_bytes: int = ROUTER_MAX_MESSAGE_BYTES,
    ) -> None:
        super().__init__("router", "all", listen, credentials=credentials)
        self.listen = listen
        self.max_message_bytes = max_message_bytes

    def start(self) -> None:
        self._access_seen = self._access_stamp()  # first: a change after it is seen later
        self.access = self._read_access() if self.credentials is not None else None
        self._open()
        if self.credentials is None:
            self.log.warning(INSECURE_WARNING)
        self.log.info(
            "zenoh router listening on %s (%s)",
            self.listen,
            "mutual TLS, access control per role" if self.access else "NO TLS, NO ACCESS CONTROL",
        )

    def _open(self) -> None:
        acl = access_control(self.access) if self.access is not None else None
        config = router_config(self.listen, self.credentials, acl, self.max_message_bytes)
        self.session = zenoh.open(config)
        if self.access is not None:
            a = self.access
            self.log.info(
                "actor identities: %d valid%s, %d revoked; shared actor identity %s",
                len(a.valid), f" ({_few(a.valid)})" if a.valid else "", len(a.revoked),
                "ALLOWED (any holder may speak for any actor id)" if a.shared else "refused",
            )  # fmt: skip

    def _access_path(self) -> Path:
        assert self.credentials is not None
        return self.credentials.ca.parent / ACCESS

    def _access_stamp(self) -> tuple[int, int, int] | None:
        """The access file's (inode, size, mtime in ns), None without one (or insecure)."""
        if self.credentials is None:
            return None
        try:
            st = os.stat(self._access_path())
        except OSError:
            return None
        return st.st_ino, st.st_size, st.st_mtime_ns

    def _read_access(self) -> ActorAccess:
        assert self.credentials is not None
        return read_access(self.credentials.ca.parent)

    def serve(self) -> None:
        """Serve; reopen with the new access control when the list of actor identities
        changes (a list that is not valid leaves the current one in force, logged)."""
        while not self.stopping.wait(ACCESS_POLL_S):
            stamp = self._access_stamp()
            if stamp == self._access_seen:
                continue
            self._access_seen = stamp
            try:
                access = self._read_access()
            except CredentialsError as err:
                self.log.error("%s: keeping the access control in force", err)
                continue
            if access == self.access:
                continue
            self.log.info("the actor identities changed: reopening with the new access control")
            assert self.session is not None
            self.session.close()
            self.session, self.access = None, access
            while self.session is None and not self.stopping.is_set():
                try:
                    self._open()
                except zenoh.ZError as err:  # e.g. the port not yet free again
                    self.log.error("could not reopen the router (%s): trying again", err)
                    self.stopping.wait(ACCESS_POLL_S)

    def on_close(self) -> None:
        self.log.info("router stopped")


def _few(names: list[str], most: int = 8) -> str:
    return ", ".join(names[:most]) + (f" and {len(names) - most} more" if len(names) > most else "")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--listen",
        default=env_default("listen"),
        help="endpoint to listen on (env CTS_LISTEN; default tls/127.0.0.1:7447, or "
        "tcp/127.0.0.1:7447 with --insecure; tls/0.0.0.0:7447 listens on every interface)",
    )
    parser.add_argument(
        "--max-message-bytes",
        type=int,
        default=int(env_default("max_message_bytes", str(ROUTER_MAX_MESSAGE_BYTES))),
        help="larger messages are dropped before they are reassembled: at least the largest "
        "run's cluster.max_message_bytes plus 1 MiB (env CTS_MAX_MESSAGE_BYTES; default "
        f"{ROUTER_MAX_MESSAGE_BYTES})",
    )
    add_security_flags(parser)
    args = parser.parse_args(argv)
    setup_logging("router")
    creds = credentials_from_args(parser, args, ROUTER)
    listen = args.listen or ("tls" if creds else "tcp") + "/127.0.0.1:7447"
    try:
        Router(listen, creds, args.max_message_bytes).run_forever()
    except CredentialsError as err:
        sys.exit(f"router: {err}")


if __name__ == "__main__":
    main()
