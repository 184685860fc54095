"""An actor: ``python -m services.actor --run NAME [--router tcp/host:7447]``.

Everything else (config, weights, env slots) comes from the cluster.
"""

from __future__ import annotations

import argparse
import os
import socket

import torch

from common.cli import add_router_flag, env_default, setup_logging
from common.config import RunConfig
from services.actor.service import ActorService


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--run",
        default=env_default("run", "cts-moe"),
        help="run name (env CTS_RUN; default cts-moe)",
    )
    parser.add_argument(
        "--id",
        default=env_default("actor_id"),
        help="actor id (env CTS_ACTOR_ID; default <host>-<pid>)",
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
    args = parser.parse_args(argv)
    setup_logging("actor")
    torch.set_num_threads(args.threads)
    actor = args.id or f"{socket.gethostname()}-{os.getpid()}".replace(".", "-")
    router = args.router or RunConfig().cluster.router
    service = ActorService(actor, args.run, router, args.metrics_port)
    service.start()
    service.run_forever()


if __name__ == "__main__":
    main()
