"""A Zenoh router (the zenoh library in router mode): ``python -m services.router``."""

from __future__ import annotations

import argparse

import zenoh

from common.cli import env_default, setup_logging
from common.service import Service
from common.transport import router_config


class Router(Service):
    """The cluster's Zenoh router: serves until SIGTERM or SIGINT."""

    def __init__(self, listen: str) -> None:
        super().__init__("router", "all", listen)  # one router serves every run
        self.listen = listen

    def start(self) -> None:
        self.session = zenoh.open(router_config(self.listen))
        self.log.info("zenoh router listening on %s", self.listen)

    def on_close(self) -> None:
        self.log.info("router stopped")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--listen",
        default=env_default("listen", "tcp/0.0.0.0:7447"),
        help="endpoint to listen on (env CTS_LISTEN; default tcp/0.0.0.0:7447)",
    )
    args = parser.parse_args(argv)
    setup_logging("router")
    Router(args.listen).run_forever()


if __name__ == "__main__":
    main()
