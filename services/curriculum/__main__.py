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
import logging
import os
import sys
from pathlib import Path

from common.cli import add_security_flags, credentials_from_args, default_router
from common.config import ConfigError, load_config, make_config


def _port(text: str) -> int:
    try:
        port = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a port number: {text!r}") from None
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"port {port} outside 0..65535")
    return port


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m services.curriculum",
        description="CTS-MoE curriculum service: slot leases and the terrain curriculum.",
    )
    p.add_argument(
        "--config", type=Path, help="run config YAML (env CTS_CONFIG; default: the paper's run)"
    )
    p.add_argument("--run-dir", type=Path, help="run folder (env CTS_RUN_DIR)")
    p.add_argument("--router", help="Zenoh router endpoint (env CTS_ROUTER)")
    p.add_argument("--metrics-port", type=_port, help="0: none (env CTS_METRICS_PORT)")
    p.add_argument("--lease-grace-s", type=float, default=10.0, help="default 10")
    add_security_flags(p)
    args = p.parse_args(argv)
    args.credentials = credentials_from_args(p, args, "curriculum")
    if not args.lease_grace_s >= 0:
        p.error("--lease-grace-s must be >= 0")
    env = os.environ
    if args.metrics_port is None and env.get("CTS_METRICS_PORT"):
        try:
            args.metrics_port = _port(env["CTS_METRICS_PORT"])
        except argparse.ArgumentTypeError as err:
            p.error(f"CTS_METRICS_PORT: {err}")
    if args.router is None:
        args.router = env.get("CTS_ROUTER") or None
    if args.config is None and env.get("CTS_CONFIG"):
        args.config = Path(env["CTS_CONFIG"])
    if args.run_dir is None and env.get("CTS_RUN_DIR"):
        args.run_dir = Path(env["CTS_RUN_DIR"])
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    logging.basicConfig(
        level=logging.INFO,
        stream=sys.stderr,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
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
