"""A short learning probe that can rank a change: a few terrains, several seeds, in process.

    python benchmarks/bench_learning_probe.py --terrains flat ascend --minutes 8 --seeds 3
        [--config configs/compact_cpu.yaml] [--set env.robot.kd=0.8 ...] [--out DIR]
        [--eval-episodes 2] [--eval-levels 0-1 2-3] [--init CHECKPOINT]

Trains the in-process trainer (``cts.runners.inprocess.Trainer``: the same env, update
and curriculum rule as the cluster, without its timing) on ``--terrains`` only, for
``--minutes`` of wall time per seed, the seeds one after the other (seed k runs with
``seed = k``). ``--set PATH=VALUE`` changes one config field (YAML value), so that two arms
of an A/B differ in that field only. Every ``--interval`` seconds it records, per terrain,
the mean curriculum level, the success, failure and leg-contact shares (a hip or thigh
touched something) of the episodes that ended in the last interval and their mean walked
distance over commanded distance (the env's
``distance / commanded_distance``, capped at 2: 0 for a robot that stands, 1 for a perfect
command follower; it moves long before the first successes). At the end of each seed it
evaluates the final policy on every probe terrain by the paper's protocol (levels 0-1,
v_x 0.5 / 0.75 / 1.0 m/s, w_z 0, ``--eval-episodes`` each) through the teacher path and
through the deployable student path (``--eval-levels`` names the level buckets: 0-1, 2-3).

``--init CHECKPOINT`` starts every seed from a trained checkpoint (weights, optimisers,
POPArt, learning rate) instead of from scratch, with fresh levels
(``trainer.max_initial_level``): a change that only shows once the policy walks, such as
the student's distillation budget, is then ranked in minutes instead of an hour. The
per-interval mean distillation loss is recorded beside the outcomes.

It prints, per time point and terrain, the mean over seeds and the spread (min-max) of
level, success, failure, leg contact and walked/commanded distance, then the evaluation (eta and
success, mean and spread over seeds, teacher and student), and writes every figure to
``probe.json`` in ``--out``.
One CPU-heavy job at a time: the figures are wall-clock bound.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cli_settings import apply_settings, with_setting  # noqa: E402

from common.tasks import TERRAINS, TRAIN_TASKS  # noqa: E402
from cts.config import RunConfig, load_config  # noqa: E402
from cts.runners.inprocess import Trainer  # noqa: E402
from evaluation.episodes import EpisodeRunner  # noqa: E402
from evaluation.protocol import LEVEL_BUCKETS, eta_summary, protocol_grid  # noqa: E402
from sim.terrains import TERRAIN_SPECS  # noqa: E402

LABEL = {s.name: s.label for s in TERRAIN_SPECS}


def probe_config(base: Path, terrains: list[str], settings: list[str], seed: int) -> RunConfig:
    """The base config file restricted to ``terrains``, with each ``PATH=VALUE`` applied."""
    data = yaml.safe_load(base.read_text()) or {}
    with_setting(data, "trainer.tasks", list(terrains))
    with_setting(data, "seed", seed)
    apply_settings(data, settings)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "probe.yaml"
        path.write_text(yaml.safe_dump(data))
        return load_config(path)


class OutcomeLog:
    """Every finished episode of the trainer's envs: (wall s, task name, success, failure,
    leg contact, walked over commanded distance)."""

    def __init__(self, trainer: Trainer) -> None:
        self.rows: list[tuple[float, str, bool, bool, bool, float]] = []
        self.t0 = time.perf_counter()
        inner = trainer.env.on_episode_end

        def record(outcomes) -> None:
            now = time.perf_counter() - self.t0
            self.rows += [(now, TRAIN_TASKS[o.task], o.success, o.failure, o.leg_contact,
                           min(o.distance / max(o.commanded_distance, 1e-6), 2.0))
                          for o in outcomes]  # fmt: skip
            inner(outcomes)

        trainer.env.on_episode_end = record

    def window(self, task: str, start: float, end: float) -> dict[str, float]:
        """Episodes of ``task`` ending in [start, end): their count, success, failure and
        leg-contact shares and mean walked/commanded distance."""
        rows = [r for r in self.rows if r[1] == task and start <= r[0] < end]
        if not rows:
            return {"episodes": 0, "success": float("nan"), "failure": float("nan"),
                    "leg_contact": float("nan"), "walked": float("nan")}  # fmt: skip
        return {"episodes": len(rows), "success": float(np.mean([r[2] for r in rows])),
                "failure": float(np.mean([r[3] for r in rows])),
                "leg_contact": float(np.mean([r[4] for r in rows])),
                "walked": float(np.mean([r[5] for r in rows]))}  # fmt: skip


Evaluation = dict[str, dict[str, dict[str, float]]]  # terrain -> level bucket -> figure


def evaluate(cfg: RunConfig, trainer: Trainer, terrains: list[str], buckets: list[str],
             episodes: int, seed: int, student: bool) -> Evaluation:  # fmt: skip
    """Protocol evaluation of the trainer's policy: terrain -> level bucket -> eta, eta std,
    success."""
    levels = tuple(lv for b in buckets for lv in LEVEL_BUCKETS[b])
    specs = protocol_grid(episodes, tuple(LABEL[t] for t in terrains), levels)
    runner = EpisodeRunner(cfg, trainer.policy, min(len(specs), 36), seed=1000 + seed,
                           student=student, terrain_seed=cfg.seed)  # fmt: skip
    trainer.policy.eval()
    records = runner.run(specs).records
    trainer.policy.train()
    etas = eta_summary(records)
    out: Evaluation = {}
    for t in terrains:
        out[t] = {}
        for b in buckets:
            rs = [r for r in records if r.terrain == LABEL[t] and r.level in LEVEL_BUCKETS[b]]
            eta, std, _ = etas[(LABEL[t], b)]
            out[t][b] = {"eta": eta, "eta_std": std,
                         "success": float(np.mean([r.success for r in rs]))}  # fmt: skip
    return out


def run_seed(args: argparse.Namespace, seed: int, out: Path) -> dict:
    cfg = probe_config(args.config, args.terrains, args.set, seed)
    run_dir = out / f"seed{seed}"
    run_dir.mkdir(parents=True, exist_ok=True)
    with (run_dir / "train.log").open("w") as train_log, contextlib.redirect_stdout(train_log):
        return train_and_evaluate(args, cfg, seed, run_dir)


def train_and_evaluate(args: argparse.Namespace, cfg: RunConfig, seed: int, run_dir: Path
                       ) -> dict:  # fmt: skip
    if args.init is not None:  # the trainer resumes from its copy; no levels are copied
        (run_dir / "checkpoints").mkdir(exist_ok=True)
        shutil.copy(args.init, run_dir / "checkpoints" / args.init.name)
    trainer = Trainer(cfg, run_dir, resume=args.init is not None)
    log = OutcomeLog(trainer)
    start = trainer.iteration
    budget = args.minutes * 60.0
    samples, next_at, last = [], args.interval, 0.0
    env_steps, distill = 0, []
    while (now := time.perf_counter() - log.t0) < budget:
        distill += [done.stats.distill_loss for done in trainer.train(1, save_at_end=False)]
        env_steps += cfg.env.num_envs * cfg.trainer.steps_per_env
        now = time.perf_counter() - log.t0
        if now >= next_at:
            levels = trainer.mean_levels()
            row = {"wall_s": round(now, 1), "iteration": trainer.iteration,
                   "env_steps": env_steps, "distill": float(np.mean(distill)),
                   "terrains": {}}  # fmt: skip
            distill = []
            for t in args.terrains:
                row["terrains"][t] = {"level": levels[t], **log.window(t, last, now)}
            samples.append(row)
            last, next_at = now, next_at + args.interval
    trainer.save()
    evals = {}
    for path in ("teacher", "student"):
        evals[path] = evaluate(cfg, trainer, args.terrains, args.eval_levels,
                               args.eval_episodes, seed, path == "student")  # fmt: skip
    return {"seed": seed, "iterations": trainer.iteration - start, "env_steps": env_steps,
            "samples": samples, "evaluation": evals}  # fmt: skip


def spread(values: list[float]) -> str:
    v = [x for x in values if x == x]
    if not v:
        return "   -            "
    return f"{np.mean(v):5.2f} ({min(v):4.2f}-{max(v):4.2f})"


def report(runs: list[dict], terrains: list[str]) -> str:
    lines = []
    points = min(len(r["samples"]) for r in runs)
    fields = ("level", "success", "failure", "leg_contact", "walked")
    for t in terrains:
        lines.append(f"{t}: mean over seeds (min-max)")
        lines.append(f"{'min':>5}  " + "".join(f"{f:<20}" for f in fields))
        for k in range(points):
            vals = [[r["samples"][k]["terrains"][t][f] for r in runs] for f in fields]
            minute = np.mean([r["samples"][k]["wall_s"] for r in runs]) / 60
            lines.append(f"{minute:5.1f}  " + "".join(f"{spread(v):<20}" for v in vals))
    minutes = [np.mean([r["samples"][k]["wall_s"] for r in runs]) / 60 for k in range(points)]
    losses = [spread([r["samples"][k]["distill"] for r in runs]) for k in range(points)]
    lines.append("distillation loss: " + ", ".join(
        f"{m:.0f} min {v.strip()}" for m, v in zip(minutes, losses, strict=True)))  # fmt: skip
    lines.append("")
    lines.append("evaluation (mean over seeds (min-max)):")
    for b in runs[0]["evaluation"]["teacher"][terrains[0]]:
        for t in terrains:
            for path in ("teacher", "student"):
                eta = [r["evaluation"][path][t][b]["eta"] for r in runs]
                succ = [r["evaluation"][path][t][b]["success"] for r in runs]
                lines.append(f"  levels {b}  {t:<10} {path:<8} eta {spread(eta)}  "
                             f"success {spread(succ)}")  # fmt: skip
    its = [r["iterations"] for r in runs]
    lines.append(f"iterations per seed: {its}")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--terrains", nargs="+", default=["flat", "ascend"], choices=TRAIN_TASKS)
    parser.add_argument("--minutes", type=float, default=8.0, help="per seed")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--config", type=Path, default=ROOT / "configs/compact_cpu.yaml")
    parser.add_argument("--set", action="append", default=[], metavar="PATH=VALUE")
    parser.add_argument("--interval", type=float, default=60.0, help="s between samples")
    parser.add_argument("--eval-episodes", type=int, default=2)
    parser.add_argument("--eval-levels", nargs="+", default=["0-1"], choices=LEVEL_BUCKETS)
    parser.add_argument("--init", type=Path, help="checkpoint to start every seed from")
    parser.add_argument("--out", type=Path, default=Path("runs/probe"))
    args = parser.parse_args()
    assert set(args.terrains) <= set(TERRAINS)
    args.out.mkdir(parents=True, exist_ok=True)
    runs = []
    for seed in range(args.first_seed, args.first_seed + args.seeds):
        print(f"seed {seed}: {args.minutes} min on {args.terrains} {args.set}", flush=True)
        runs.append(run_seed(args, seed, args.out))
        (args.out / "probe.json").write_text(json.dumps(
            {"terrains": args.terrains, "settings": args.set, "minutes": args.minutes,
             "config": str(args.config), "init": args.init and str(args.init), "runs": runs},
            indent=1))  # fmt: skip
    print(report(runs, args.terrains), flush=True)


if __name__ == "__main__":
    main()
