"""The learner service: ``python -m services.learner --config FILE --run-dir DIR
--credentials DIR``."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

from common.cli import (
    add_router_flag,
    add_security_flags,
    credentials_from_args,
    default_router,
    env_default,
    setup_logging,
)
from common.config import load_config, make_config
from services.learner.service import LearnerService


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--config",
        type=Path,
        default=env_default("config"),
        help="YAML overrides (env CTS_CONFIG; default: the paper's run)",
    )
    parser.add_argument(
        "--run-dir",
        type=Path,
        default=env_default("run_dir"),
        help="checkpoints go here (env CTS_RUN_DIR; default runs/<name>)",
    )
    parser.add_argument(
        "--metrics-port",
        type=int,
        default=env_default("metrics_port"),
        help="Prometheus port (env CTS_METRICS_PORT; default from config)",
    )
    parser.add_argument(
        "--threads",
        type=int,
        default=int(env_default("threads", "0")),
        help="torch threads for the update (env CTS_THREADS; default: trainer.torch_threads)",
    )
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
    port = None if args.metrics_port is None else int(args.metrics_port)
    router = args.router or default_router(creds, cfg.cluster.router)
    service = LearnerService(cfg, run_dir, router, port, int(args.threads), creds)
    sys.exit(service.run_forever())


if __name__ == "__main__":
    main()
