"""An actor: ``python -m services.actor --run NAME --credentials DIR [--router tls/host:7447]``.

Everything else (config, weights, env slots) comes from the cluster. ``DIR`` is one actor
identity (an ``actors/<id>`` folder that ``python -m common.credentials`` writes: the
cluster's ``ca.pem``, ``actor.pem``, ``actor.key``), whose actor id the actor takes, or a
folder of them (``actors/``, or the credentials folder), from which it takes ``--id``'s or
the first one no other actor on this machine holds (``common.credentials.actor_identity``).
"""

from __future__ import annotations

import argparse
import os
import socket
import sys

import torch

from common.cli import (
    add_metrics_port_flag,
    add_router_flag,
    add_security_flags,
    add_threads_flag,
    default_router,
    env_default,
    setup_logging,
)
from common.config import ConfigError
from common.credentials import CredentialsError, actor_identity
from common.keys import Keys
from cts.config import RunConfig, load_config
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
        help="actor id: 1 to 64 letters, digits, '_' or '-' (env CTS_ACTOR_ID; default: the "
        "identity's, or <host>-<pid> with --insecure)",
    )
    add_metrics_port_flag(parser, "0")
    add_threads_flag(parser, "inference", "1")
    add_router_flag(parser)
    add_security_flags(parser)
    args = parser.parse_args(argv)
    setup_logging("actor")
    creds, actor = None, args.id
    if args.insecure:
        actor = actor or f"{socket.gethostname()}-{os.getpid()}".replace(".", "-")[-64:]
    elif not args.credentials:
        parser.error(
            "no credentials: pass --credentials DIR (env CTS_CREDENTIALS; an actor identity "
            "from python -m common.credentials), or --insecure to run without TLS"
        )
    else:
        try:
            identity = actor_identity(args.credentials, args.id)
        except CredentialsError as err:
            parser.error(str(err))
        creds, actor = identity.credentials, identity.actor  # held while main runs
    try:
        args.run = run_name(args.run)
    except (ConfigError, OSError) as err:
        parser.error(f"CTS_CONFIG: {err}")
    try:
        Keys(args.run).rollout(actor)
    except ValueError as err:
        parser.error(f"--id/--run: {err}")
    torch.set_num_threads(args.threads or 1)
    router = args.router or default_router(creds, RunConfig().cluster.router)
    service = ActorService(actor, args.run, router, args.metrics_port or 0, credentials=creds)
    sys.exit(service.run_forever())


if __name__ == "__main__":
    main()
