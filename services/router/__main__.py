"""A Zenoh router (the zenoh library in router mode): ``python -m services.router``."""

from __future__ import annotations

import argparse
import logging
import signal
import threading

import zenoh

from common.cli import env_default, setup_logging
from common.transport import router_config


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--listen",
        default=env_default("listen", "tcp/0.0.0.0:7447"),
        help="endpoint to listen on (env CTS_LISTEN; default tcp/0.0.0.0:7447)",
    )
    args = parser.parse_args(argv)
    setup_logging("router")
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    session = zenoh.open(router_config(args.listen))
    logging.info("zenoh router listening on %s", args.listen)
    stop.wait()
    session.close()
    logging.info("router stopped")


if __name__ == "__main__":
    main()
