"""Evaluate checkpoints the way the paper does: ``python -m evaluation``.

    python -m evaluation --out eval/ \\
        --checkpoint cts-moe=runs/cts-moe/checkpoints/model_015000.pt \\
        --checkpoint single=runs/single/model_015000.pt@configs/experiments/cts_single.yaml \\
        [--episodes 15] [--terrains F A G] [--levels 0 5] [--teacher] [--workers 2]

Each ``NAME=PATH[@CONFIG]`` is one method (a column group of the tables); CONFIG says what
its networks are (default: ``--config``) and a checkpoint that does not fit it is refused,
naming every difference. Every method runs the same protocol grid in the env of ``--config``
with the same seed. Writes Table 2 (tracking error) and Table 3 (success rate) as Markdown
and CSV, per method an expert-usage and an expert-similarity heatmap and the router's
weights along a long course of seen and unseen terrains (``evaluation/course.py``), and,
where a method's run folder holds a curriculum state, the highest level per terrain.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

from common.tasks import NUM_LEVELS, TRAIN_TASKS
from cts.config import RunConfig, load_config, make_config
from cts.storage.checkpoint import (
    CheckpointError,
    IncompatibleCheckpointError,
    load_checkpoint,
)
from evaluation.course import run_course
from evaluation.episodes import load_policy
from evaluation.figures import (
    expert_similarity_heatmap,
    expert_usage_heatmap,
    router_along_course,
)
from evaluation.protocol import COMMANDS_VX, PROTOCOL_TERRAINS, protocol_grid
from evaluation.tables import write_tables
from evaluation.workers import Method, evaluate


def parse_method(text: str, eval_cfg: RunConfig) -> Method:
    """``NAME=PATH[@CONFIG]``; raises ValueError naming what is wrong."""
    name, sep, rest = text.partition("=")
    if not sep or not name or not rest:
        raise ValueError(f"--checkpoint {text!r}: expected NAME=PATH[@CONFIG]")
    path, _, config = rest.partition("@")
    cfg = load_config(Path(config)) if config else eval_cfg
    return Method(name, Path(path), cfg.model_copy(update={"env": eval_cfg.env}))


def max_levels(method: Method) -> dict[str, int] | None:
    """Highest curriculum level per training terrain: the learner checkpoint's record of
    the highest any slot has held, else the levels the slots hold now in the curriculum
    state of the checkpoint's run folder (``<run>/checkpoints/<file>`` or
    ``<run>/<file>``); None without either."""
    try:
        saved = load_checkpoint(method.checkpoint).get("curriculum_max_level")
    except CheckpointError:
        saved = None
    if saved:
        return {str(k): int(v) for k, v in saved.items()}
    name = method.cfg.cluster.curriculum_state
    found = [d / name for d in method.checkpoint.parents[:2] if (d / name).is_file()]
    if not found:
        return None
    out: dict[str, int] = {}
    for s in json.loads(found[0].read_text()).get("slots", []):
        task, level = int(s["task"]), int(s["level"])
        if 0 <= task < len(TRAIN_TASKS) and 0 <= level < NUM_LEVELS:
            terrain = TRAIN_TASKS[task]
            out[terrain] = max(out.get(terrain, 0), level)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--checkpoint", action="append", required=True, metavar="NAME=PATH[@CONFIG]"
    )
    parser.add_argument("--config", type=Path, help="the evaluation env (default: the paper's)")
    parser.add_argument("--out", type=Path, required=True, help="folder for tables and figures")
    parser.add_argument("--episodes", type=int, default=15, help="per (terrain, level, command)")
    parser.add_argument("--terrains", nargs="+", default=list(PROTOCOL_TERRAINS))
    parser.add_argument("--levels", nargs="+", type=int, default=list(range(NUM_LEVELS)))
    parser.add_argument("--commands", nargs="+", type=float, default=list(COMMANDS_VX))
    parser.add_argument("--envs", type=int, default=64, help="env slots per process")
    parser.add_argument("--workers", type=int, default=1, help="processes per method")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--teacher", action="store_true", help="teacher path, not the student")
    parser.add_argument("--course-level", type=int, default=2, help="the long course's level")
    parser.add_argument("--course-speed", type=float, default=0.75, help="on the course, m/s")
    parser.add_argument(
        "--course-seconds", type=float, help="time limit on the course (default: 1.5 x needed)"
    )
    args = parser.parse_args(argv)
    eval_cfg = load_config(args.config) if args.config else make_config()
    try:
        specs = protocol_grid(args.episodes, tuple(args.terrains), tuple(args.levels),
                              tuple(args.commands))  # fmt: skip
        methods = [parse_method(m, eval_cfg) for m in args.checkpoint]
    except ValueError as err:
        parser.error(str(err))
    args.out.mkdir(parents=True, exist_ok=True)
    results, levels = {}, {}
    for m in methods:
        torch.manual_seed(args.seed)
        try:
            res = evaluate(m, specs, args.envs, args.seed, not args.teacher, args.workers)
        except (CheckpointError, IncompatibleCheckpointError) as err:
            print(f"{m.name}: {err}", file=sys.stderr)
            return 2
        results[m.name] = res.records
        terrains, usage = res.usage()
        expert_usage_heatmap(usage, terrains, args.out / f"expert_usage_{m.name}.png",
                             title=f"Expert usage per terrain: {m.name}")  # fmt: skip
        expert_similarity_heatmap(
            res.similarity(), args.out / f"expert_similarity_{m.name}.png",
            title=f"Expert action similarity: {m.name}",
        )  # fmt: skip
        policy, _ = load_policy(m.checkpoint, m.cfg)
        run = run_course(m.cfg, policy, args.course_level, args.course_speed, seed=args.seed,
                         max_seconds=args.course_seconds)  # fmt: skip
        done = "completed" if run.completed else f"stopped at {run.distance[-1]:.1f} m"
        router_along_course(
            run.distance, run.weights, run.segments, args.out / f"router_course_{m.name}.png",
            title=f"Router weights along the course (level {args.course_level}): {m.name}, "
            f"{done}",
        )  # fmt: skip
        if (lv := max_levels(m)) is not None:
            levels[m.name] = lv
    for path in write_tables(args.out, results, levels or None):
        print(path)
    print((args.out / "table2_tracking_error.md").read_text())
    print((args.out / "table3_success_rate.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
