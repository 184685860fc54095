"""An actor: ``python -m services.actor --run NAME --credentials DIR [--router tls/host:7447]``.

Everything else (config, weights, env slots) comes from the cluster. ``DIR`` needs the
cluster's ``ca.pem`` and an actor identity (``actor.pem``, ``actor.key``): the
``actor-bundle`` folder that ``python -m common.credentials`` writes.
"""

from __future__ import annotations

import argparse
import os
import socket
import sys

import torch

from common.cli import (
    add_router_flag,
    add_security_flags,
    credentials_from_args,
    default_router,
    env_default,
    setup_logging,
)
from common.config import ConfigError, RunConfig, load_config
from common.keys import Keys
from services.actor.service import ActorService


def run_name(flag: str | None) -> str:
    """The run to join: ``--run``, else ``CTS_RUN``, else the name of the config file that
    ``CTS_CONFIG`` names (as the other services of a compose cluster read it), else the
    default run's."""
    if flag:
        return flag
    if run := env_default("run"):
        return run
    if path := env_default("config"):
        return load_config(path).name
    return RunConfig().name


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--run",
        help="run name (env CTS_RUN; else the name in the config CTS_CONFIG names; default "
        "cts-moe)",
    )
    parser.add_argument(
        "--id",
        default=env_default("actor_id"),
        help="actor id: 1 to 64 letters, digits, '_' or '-' (env CTS_ACTOR_ID; default "
        "<host>-<pid>)",
    )
    parser.add_argument(
        "--metrics-port",
        type=int,
        default=int(env_default("metrics_port", "0")),
        help="Prometheus port (env CTS_METRICS_PORT; 0: none)",
    )
    parser.add_argument(
        "--threads",
        type=int,
        default=int(env_default("threads", "1")),
        help="torch threads for inference (env CTS_THREADS; default 1)",
    )
    add_router_flag(parser)
    add_security_flags(parser)
    args = parser.parse_args(argv)
    setup_logging("actor")
    creds = credentials_from_args(parser, args, "actor")
    try:
        args.run = run_name(args.run)
    except (ConfigError, OSError) as err:
        parser.error(f"CTS_CONFIG: {err}")
    actor = args.id or f"{socket.gethostname()}-{os.getpid()}".replace(".", "-")[-64:]
    try:
        Keys(args.run).rollout(actor)
    except ValueError as err:
        parser.error(f"--id/--run: {err}")
    torch.set_num_threads(args.threads)
    router = args.router or default_router(creds, RunConfig().cluster.router)
    service = ActorService(actor, args.run, router, args.metrics_port, credentials=creds)
    sys.exit(service.run_forever())


if __name__ == "__main__":
    main()
