"""The learner service: ``python -m services.learner --config FILE --run-dir DIR
--credentials DIR``."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

from common.cli import (
    add_metrics_port_flag,
    add_router_flag,
    add_run_flags,
    add_security_flags,
    add_threads_flag,
    credentials_from_args,
    default_router,
    env_default,
    setup_logging,
)
from cts.config import load_config, make_config
from services.learner.service import LearnerService


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_run_flags(parser)
    add_metrics_port_flag(parser, "cluster.metrics_port_learner")
    add_threads_flag(parser, "the update", "trainer.torch_threads")
    parser.add_argument(
        "--iterations",
        type=int,
        default=env_default("iterations"),
        help="train until this iteration (env CTS_ITERATIONS; default trainer.iterations); "
        "a complete run resumed with more goes on",
    )
    parser.add_argument(
        "--device",
        default=env_default("device"),
        help="torch device of the update, e.g. cuda (env CTS_DEVICE; default trainer.device)",
    )
    add_router_flag(parser)
    add_security_flags(parser)
    args = parser.parse_args(argv)
    setup_logging("learner")
    creds = credentials_from_args(parser, args, "learner")
    cfg = load_config(args.config) if args.config else make_config()
    if args.iterations is not None:
        if int(args.iterations) < 1:
            parser.error(f"--iterations must be at least 1, got {args.iterations}")
        trainer = cfg.trainer.model_copy(update={"iterations": int(args.iterations)})
        cfg = cfg.model_copy(update={"trainer": trainer})
    if args.device:
        try:
            device = torch.device(args.device)
        except RuntimeError as err:
            parser.error(f"--device {args.device!r}: {err}")
        if device.type == "cuda" and not torch.cuda.is_available():
            parser.error(f"--device {args.device}: this torch ({torch.__version__}) sees no CUDA "
                         "device (a CPU build, or no GPU here; CTS_LOCK=requirements/gpu.lock "
                         "./scripts/install installs the CUDA build)")  # fmt: skip
        trainer = cfg.trainer.model_copy(update={"device": args.device})
        cfg = cfg.model_copy(update={"trainer": trainer})
    run_dir = args.run_dir or Path(cfg.trainer.log_dir) / cfg.name
    router = args.router or default_router(creds, cfg.cluster.router)
    service = LearnerService(cfg, run_dir, router, args.metrics_port, args.threads, creds)
    sys.exit(service.run_forever())


if __name__ == "__main__":
    main()
