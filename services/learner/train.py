"""Train CTS-MoE in one process: ``python -m services.learner.train --config FILE``.

Writes checkpoints and TensorBoard scalars under ``<log_dir>/<name>/`` and resumes from the
newest checkpoint there unless ``--fresh`` is given.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from common.config import load_config, make_config
from services.learner.trainer import Trainer


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, help="YAML overrides (default: the paper's run)")
    parser.add_argument("--iterations", type=int, help="iterations to run (default: config)")
    parser.add_argument("--run-dir", type=Path, help="default: <trainer.log_dir>/<name>")
    parser.add_argument("--fresh", action="store_true", help="ignore existing checkpoints")
    args = parser.parse_args(argv)
    cfg = load_config(args.config) if args.config else make_config()
    run_dir = args.run_dir or Path(cfg.trainer.log_dir) / cfg.name
    trainer = Trainer(cfg, run_dir, resume=not args.fresh)
    total = cfg.trainer.iterations if args.iterations is None else args.iterations
    print(
        f"training {cfg.name}: {cfg.env.num_envs} envs x {cfg.trainer.steps_per_env} steps per "
        f"iteration on {cfg.trainer.device}, writing to {run_dir}",
        flush=True,
    )
    trainer.train(max(total - trainer.iteration, 0) if args.iterations is None else total)


if __name__ == "__main__":
    main()
