"""A Zenoh router (the zenoh library in router mode): ``python -m services.router``.

With credentials (``--credentials DIR``, env ``CTS_CREDENTIALS``; made by
``python -m common.credentials DIR``) it listens on TLS, accepts only clients whose
certificate the cluster's CA signed, and grants each role its operations
(``services/router/access_control.py``). ``--insecure`` runs it on plain TCP with no
authentication at all, and says so in its log.
"""

from __future__ import annotations

import argparse

import zenoh

from common.cli import add_security_flags, credentials_from_args, env_default, setup_logging
from common.credentials import ROUTER, Credentials
from common.service import Service
from common.transport import DEFAULT_MAX_MESSAGE_BYTES, INSECURE_WARNING, router_config
from services.router.access_control import access_control

# the router carries every run's messages: room for the largest a run may send (the default
# ``cluster.max_message_bytes``), plus Zenoh's own framing
ROUTER_MAX_MESSAGE_BYTES = DEFAULT_MAX_MESSAGE_BYTES + 2**20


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
        acl = access_control() if self.credentials is not None else None
        config = router_config(self.listen, self.credentials, acl, self.max_message_bytes)
        self.session = zenoh.open(config)
        if self.credentials is None:
            self.log.warning(INSECURE_WARNING)
        self.log.info(
            "zenoh router listening on %s (%s)",
            self.listen,
            "mutual TLS, access control per role" if acl else "NO TLS, NO ACCESS CONTROL",
        )

    def on_close(self) -> None:
        self.log.info("router stopped")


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
    Router(listen, creds, args.max_message_bytes).run_forever()


if __name__ == "__main__":
    main()
