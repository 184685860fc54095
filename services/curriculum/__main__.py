"""``python -m services.curriculum --config FILE --run-dir DIR --credentials DIR [--router EP]
[--metrics-port N] [--lease-grace-s S]``

Flags override the environment (``CTS_ROUTER``, ``CTS_RUN_DIR``, ``CTS_METRICS_PORT``),
which overrides the config (``cluster.router``, ``trainer.log_dir / name``,
``cluster.metrics_port_curriculum``; port 0: no metrics endpoint). Runs until SIGTERM or
SIGINT, then saves the state and exits 0; exits 3 when the learner's config differs or a
curriculum service of the run is already live. ``--lease-grace-s``: how long leases restored
from the state file wait for their actor (liveliness token, request or outcomes) before
they are released.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from common.cli import (
    add_metrics_port_flag,
    add_router_flag,
    add_run_flags,
    add_security_flags,
    credentials_from_args,
    default_router,
    setup_logging,
)
from common.config import ConfigError
from cts.config import load_config, make_config


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m services.curriculum",
        description="CTS-MoE curriculum service: slot leases and the terrain curriculum.",
    )
    add_run_flags(p)
    add_metrics_port_flag(p, "cluster.metrics_port_curriculum")
    p.add_argument("--lease-grace-s", type=float, default=10.0, help="default 10")
    add_router_flag(p)
    add_security_flags(p)
    args = p.parse_args(argv)
    args.credentials = credentials_from_args(p, args, "curriculum")
    if not args.lease_grace_s >= 0:
        p.error("--lease-grace-s must be >= 0")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    setup_logging("curriculum")
    try:
        cfg = load_config(args.config) if args.config else make_config()
    except (ConfigError, OSError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    from services.curriculum.service import CurriculumService

    run_dir = args.run_dir or Path(cfg.trainer.log_dir) / cfg.name
    router = args.router or default_router(args.credentials, cfg.cluster.router)
    try:
        service = CurriculumService(
            cfg, run_dir, router, metrics_port=args.metrics_port,
            lease_grace_s=args.lease_grace_s, credentials=args.credentials,
        )  # fmt: skip
    except OSError as err:  # a state file that cannot be read (not a corrupt one)
        print(f"error: cannot read the curriculum state: {err}", file=sys.stderr)
        return 2
    status = service.run_forever()
    return 3 if service.refused else status


if __name__ == "__main__":
    sys.exit(main())
