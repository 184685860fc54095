"""Command-line plumbing shared by the services: endpoints from flags or the environment."""

from __future__ import annotations

import argparse
import logging
import os


def env_default(name: str, fallback: str | None = None) -> str | None:
    """The value of environment variable ``CTS_<NAME>``, else ``fallback``."""
    return os.environ.get(f"CTS_{name.upper()}", fallback)


def add_router_flag(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--router",
        default=env_default("router"),
        help="Zenoh router endpoint (env CTS_ROUTER; default: the config's cluster.router, "
        "tcp/127.0.0.1:7447)",
    )


def setup_logging(name: str) -> None:
    logging.basicConfig(
        level=os.environ.get("CTS_LOG_LEVEL", "INFO"),
        format=f"%(asctime)s {name} %(levelname)s %(message)s",
        datefmt="%H:%M:%S",
    )
