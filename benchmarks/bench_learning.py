"""Learning on this machine: the README's main job for a wall-clock budget, then evaluation.

    python benchmarks/bench_learning.py [--minutes 60] [--config configs/compact_cpu.yaml]
        [--actors 2] [--out runs/bench-learning] [--interval 30] [--eval-episodes 3]
        [--set cluster.chunks_ahead=2 ...] [--init CHECKPOINT]

Runs the local cluster (``python -m services.cluster``: router, learner, curriculum service
and ``--actors`` actors) on a fresh run folder, with the config's iteration budget lifted so
that only ``--minutes`` ends it. Every ``--interval`` seconds it reads the services'
Prometheus endpoints and records, per terrain:
- the mean curriculum level (curriculum service);
- the success rate over the last ``--window`` minutes of episodes (curriculum service's
  episode counts by outcome), and the failure rate;
- the mean episode length (learner);
- the tracking reward as a fraction of its maximum (actors: velocity tracking, or the
  waypoint term on the point-tracking tasks);
- the actors' episode counts by what ended them (``ends_<cause>``) and the episodes, and
  the successes, in which a hip or thigh touched something (cumulative).
Every checkpoint is kept, so that earlier ones can be evaluated afterwards (time-to-walk).
It writes ``learning.csv`` (one row per sample and terrain) and ``learning.png`` (each
figure against wall time; the episode length as a running mean), stops the cluster with
Ctrl-C's path (the learner writes a checkpoint), and runs the evaluation command on that
checkpoint through the student path and through the teacher path: every training terrain,
levels 0-3, v_x 0.5 / 0.75 / 1.0 m/s, ``--eval-episodes`` each, printing eta and success
per terrain and level bucket (``eval_student/`` and ``eval_teacher/`` hold its tables;
the success table pools levels 0-3), then again at levels 0-1 only, for the success rate
the goals name (``eval01_student/``, ``eval01_teacher/``).
Then time-to-walk: the checkpoints nearest to every 5 minutes of the run are evaluated
together on flat ground (levels 0-1, the same commands, ``--eval-episodes`` each; the
student path) and the first one whose eta is at most 0.20 is named (``time_to_walk/``).
``--eval-episodes 0`` skips them. ``--set PATH=VALUE`` changes one config field (YAML
value) and ``--init CHECKPOINT`` starts the learner from a trained checkpoint with fresh
levels, so that the arms of an A/B differ in one field and start where the policy walks.
Each row also carries the learner's chunks used so far, their mean policy lag (versions)
and the chunks dropped as stale.
``--post-only`` runs just these evaluations on an existing ``--out``; ``--plot-runs A B``
draws several finished runs into one figure (mean and min-max band).
"""

from __future__ import annotations

import argparse
import csv
import os
import shutil
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cli_settings import apply_settings  # noqa: E402

from cts.storage.checkpoint import PATTERN  # noqa: E402
from evaluation.protocol import SEEN_TERRAINS  # noqa: E402
from sim.terminations import END_CAUSES  # noqa: E402

FIELDS = ["wall_s", "env_steps", "iteration", "terrain", "level_mean", "episodes",
          "successes", "failures", "success_rate", "failure_rate", "episode_length",
          "tracking_fraction",
          *(f"ends_{c}" for c in END_CAUSES), "leg_contact_episodes",
          "leg_contact_successes", "chunks_used", "policy_lag_mean", "chunks_stale"]  # fmt: skip


def scrape(port: int) -> list[tuple[str, dict[str, str], float]]:
    """(name, labels, value) of every sample on a local endpoint; [] when unreachable."""
    from prometheus_client.parser import text_string_to_metric_families

    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5) as r:
            text = r.read().decode()
    except OSError:
        return []
    return [(s.name, s.labels, s.value) for f in text_string_to_metric_families(text)
            for s in f.samples]  # fmt: skip


def by_terrain(samples, name: str, **match: str) -> dict[str, list[float]]:
    """Values of metric ``name`` per terrain label, for samples whose labels match."""
    out: dict[str, list[float]] = {}
    for n, labels, v in samples:
        if n == name and all(labels.get(k) == want for k, want in match.items()):
            out.setdefault(labels.get("terrain", ""), []).append(v)
    return out


def total(samples, name: str) -> float:
    return sum(v for n, _, v in samples if n == name)


class Recorder:
    """Samples the cluster's endpoints and turns cumulative counts into windowed rates."""

    def __init__(self, base_port: int, actors: int, window_s: float) -> None:
        self.base, self.actors, self.window_s = base_port, actors, window_s
        self.history: list[tuple[float, dict[str, dict[str, float]]]] = []  # counts per sample
        self.rows: list[dict] = []

    def sample(self, wall_s: float, tasks: tuple[str, ...]) -> list[dict]:
        learner, curriculum = scrape(self.base), scrape(self.base + 1)
        actors = [s for i in range(self.actors) for s in scrape(self.base + 2 + i)]
        level = by_terrain(curriculum, "curriculum_level_mean")
        ep_len = by_terrain(learner, "learner_episode_length_steps")
        tracking = by_terrain(actors, "actor_tracking_reward_fraction")
        ends = {c: by_terrain(actors, "actor_episode_ends_total", cause=c) for c in END_CAUSES}
        legs = {k: by_terrain(actors, "actor_leg_contact_episodes_total", outcome=k)
                for k in ("success", "failure", "neither")}  # fmt: skip
        counts = {
            t: {o: sum(by_terrain(curriculum, "curriculum_episodes_total", outcome=o).get(t, []))
                for o in ("success", "failure", "neither")}
            for t in tasks
        }  # fmt: skip
        self.history.append((wall_s, counts))
        lag_n = total(learner, "learner_policy_lag_versions_count")
        lag_sum = total(learner, "learner_policy_lag_versions_sum")
        stale = sum(v for n, labels, v in learner if n == "learner_messages_dropped_total"
                    and labels.get("reason") == "stale")  # fmt: skip
        then = next((c for w, c in self.history if w >= wall_s - self.window_s), counts)
        rows = []
        for t in tasks:
            d = {o: counts[t][o] - then[t][o] for o in counts[t]}
            n = sum(d.values())
            rows.append({
                "wall_s": round(wall_s, 1),
                "env_steps": int(total(learner, "learner_env_steps_total")),
                "iteration": int(total(learner, "learner_iteration")),
                "terrain": t,
                "level_mean": _mean(level.get(t)),
                "episodes": int(sum(counts[t].values())),
                "successes": int(counts[t]["success"]),
                "failures": int(counts[t]["failure"]),
                "success_rate": d["success"] / n if n else float("nan"),
                "failure_rate": d["failure"] / n if n else float("nan"),
                "episode_length": _mean(ep_len.get(t)),
                "tracking_fraction": _mean(tracking.get(t)),
                **{f"ends_{c}": int(sum(ends[c].get(t, []))) for c in END_CAUSES},
                "leg_contact_episodes": int(sum(sum(v.get(t, [])) for v in legs.values())),
                "leg_contact_successes": int(sum(legs["success"].get(t, []))),
                "chunks_used": int(lag_n),
                "policy_lag_mean": lag_sum / lag_n if lag_n else float("nan"),
                "chunks_stale": int(stale),
            })  # fmt: skip
        self.rows += rows
        return rows


def _mean(values: list[float] | None) -> float:
    return sum(values) / len(values) if values else float("nan")


def write_csv(rows: list[dict], path: Path) -> None:
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=FIELDS)
        w.writeheader()
        w.writerows(rows)


SMOOTH = 10  # samples in the episode-length panel's running mean (5 min at 30 s)


def _running_mean(values: list[float], k: int) -> list[float]:
    out = []
    for i in range(len(values)):
        window = [v for v in values[max(0, i - k + 1) : i + 1] if v == v]
        out.append(sum(window) / len(window) if window else float("nan"))
    return out


def plot(runs: list[list[dict]], tasks: tuple[str, ...], path: Path, title: str) -> None:
    """Per terrain against wall time: one run's curves, or over several runs their mean
    with the band between the lowest and the highest (samples matched by their index)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    panels = [("level_mean", "mean curriculum level", (0, 5)),
              ("success_rate", "success rate (window)", (0, 1)),
              ("episode_length", f"mean episode length (steps, running mean of {SMOOTH})", None),
              ("tracking_fraction", "tracking reward / max", None)]  # fmt: skip
    fig, axes = plt.subplots(2, 2, figsize=(12, 8), sharex=True)
    for ax, (key, label, ylim) in zip(axes.flat, panels, strict=True):
        for t in tasks:
            per_run = [[r for r in rows if r["terrain"] == t] for rows in runs]
            n = min(len(p) for p in per_run)
            if n == 0:
                continue
            x = np.array([float(r["wall_s"]) for r in per_run[0][:n]]) / 60
            y = np.array([[float(r[key]) for r in p[:n]] for p in per_run])
            if key == "episode_length":
                y = np.array([_running_mean(list(v), SMOOTH) for v in y])
            (line,) = ax.plot(x, np.nanmean(y, axis=0), label=t)
            if len(runs) > 1:
                ax.fill_between(x, np.nanmin(y, axis=0), np.nanmax(y, axis=0),
                                color=line.get_color(), alpha=0.2)  # fmt: skip
        ax.set_ylabel(label)
        if ylim:
            ax.set_ylim(*ylim)
        ax.grid(alpha=0.3)
    for ax in axes[1]:
        ax.set_xlabel("wall time (min)")
    axes[0, 0].legend(fontsize=8, ncol=2)
    fig.suptitle(title if len(runs) == 1 else f"{title}: mean of {len(runs)} runs, band min-max")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def evaluate(checkpoint: Path, config: Path, out: Path, episodes: int, teacher: bool,
             levels: tuple[int, ...] = (0, 1, 2, 3)) -> str:  # fmt: skip
    """Runs the evaluation command (every training terrain at ``levels``, the student path
    or the teacher's); returns its tables of eta and success (Markdown)."""
    cmd = [sys.executable, "-m", "evaluation", "--config", str(config), "--out", str(out),
           "--checkpoint", f"final={checkpoint}@{config}", "--terrains", *SEEN_TERRAINS,
           "--levels", *map(str, levels), "--commands", "0.5", "0.75", "1.0",
           "--episodes", str(episodes), "--course-seconds", "5",
           *(["--teacher"] if teacher else [])]  # fmt: skip
    out.mkdir(parents=True, exist_ok=True)
    with (out / "evaluation.log").open("wb") as log:
        subprocess.run(cmd, check=True, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)
    return "\n".join(
        (out / name).read_text() for name in ("table2_tracking_error.md", "table3_success_rate.md")
    )


def read_csv(path: Path) -> list[dict]:
    with path.open() as f:
        return list(csv.DictReader(f))


def time_to_walk(
    rows: list[dict], run_dir: Path, config: Path, out: Path, episodes: int, every_min: float = 5.0
) -> str:
    """Flat eta (levels 0-1, student path) of the checkpoint nearest to every ``every_min``
    minutes of the run, as a Markdown table, and the first time it is at most 0.20."""
    ckpts = {int(p.stem.split("_")[1]): p for p in (run_dir / "checkpoints").glob("model_*.pt")}
    if not ckpts:
        return "no checkpoints"
    marks: dict[str, tuple[float, int]] = {}
    last = float(rows[-1]["wall_s"])
    minute = every_min
    while minute * 60 <= last + 1:
        row = min(rows, key=lambda r: abs(float(r["wall_s"]) - minute * 60))
        it = min(ckpts, key=lambda i: abs(i - int(row["iteration"])))
        marks[f"min{minute:g}"] = (minute, it)
        minute += every_min
    cmd = [sys.executable, "-m", "evaluation", "--config", str(config), "--out", str(out),
           "--terrains", "F", "--levels", "0", "1", "--commands", "0.5", "0.75", "1.0",
           "--episodes", str(episodes), "--course-seconds", "1"]  # fmt: skip
    for name, (_, it) in marks.items():
        cmd += ["--checkpoint", f"{name}={ckpts[it]}@{config}"]
    out.mkdir(parents=True, exist_ok=True)
    with (out / "evaluation.log").open("wb") as log:
        subprocess.run(cmd, check=True, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)
    eta = {r["method"]: float(r["eta_mean"]) for r in read_csv(out / "table2_tracking_error.csv")
           if r["bucket"] == "0-1"}  # fmt: skip
    lines = ["| minutes | iteration | flat eta (levels 0-1) |", "|---|---|---|"]
    first = None
    for name, (minute, it) in marks.items():
        lines.append(f"| {minute:g} | {it} | {eta[name]:.3f} |")
        if first is None and eta[name] <= 0.20:
            first = minute
    lines.append("")
    lines.append(f"time-to-walk (flat eta <= 0.20): {first:g} min" if first is not None
                 else "time-to-walk: flat eta stayed above 0.20")  # fmt: skip
    return "\n".join(lines)


def post(out: Path, config: Path, episodes: int) -> None:
    """The evaluation of the last checkpoint and time-to-walk, on a finished run."""
    run_dir = out / "run"
    checkpoints = sorted((run_dir / "checkpoints").glob("model_*.pt"))
    if not checkpoints:
        sys.exit("no checkpoint to evaluate")
    for path in ("student", "teacher"):
        print(f"evaluating {checkpoints[-1].name} ({path} path)")
        print(evaluate(checkpoints[-1], config, out / f"eval_{path}", episodes, path == "teacher"))
        print(f"levels 0-1 only ({path} path)")
        print(evaluate(checkpoints[-1], config, out / f"eval01_{path}", episodes,
                       path == "teacher", levels=(0, 1)))  # fmt: skip
    print(time_to_walk(read_csv(out / "learning.csv"), run_dir, config, out / "time_to_walk",
                       episodes))  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=60.0)
    parser.add_argument("--config", type=Path, default=ROOT / "configs" / "compact_cpu.yaml")
    parser.add_argument("--actors", type=int, default=2)
    parser.add_argument("--out", type=Path, default=ROOT / "runs" / "bench-learning")
    parser.add_argument("--interval", type=float, default=30.0, help="s between samples")
    parser.add_argument("--window", type=float, default=5.0, help="min, success-rate window")
    parser.add_argument("--eval-episodes", type=int, default=3, help="0: no evaluation")
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="PATH=VALUE",
        help="one config field (YAML value), e.g. cluster.chunks_ahead=2",
    )
    parser.add_argument("--init", type=Path, help="checkpoint the learner starts from")
    parser.add_argument("--port", type=int, default=17447, help="router port")
    parser.add_argument("--metrics-base", type=int, default=19100)
    parser.add_argument("--post-only", action="store_true",
                        help="only the evaluations, on the finished run in --out")  # fmt: skip
    parser.add_argument("--plot-runs", type=Path, nargs="+", metavar="DIR",
                        help="only the figure: the runs in these --out folders together, "
                        "into --out/learning.png")  # fmt: skip
    args = parser.parse_args()
    from common.tasks import TRAIN_TASKS

    out = args.out.resolve()
    if args.plot_runs:
        out.mkdir(parents=True, exist_ok=True)
        runs = [read_csv(d / "learning.csv") for d in args.plot_runs]
        plot(runs, TRAIN_TASKS, out / "learning.png", f"{args.config.name}, {args.actors} actors")
        return
    if args.post_only:
        if args.eval_episodes < 1:
            sys.exit(f"--post-only evaluates: --eval-episodes {args.eval_episodes} must be >= 1")
        post(out, out / "config.yaml", args.eval_episodes)
        return
    run_dir = out / "run"
    if args.init is not None and not (args.init.is_file() and PATTERN.match(args.init.name)):
        sys.exit(f"--init {args.init}: not a checkpoint file named model_<iteration>.pt")
    if run_dir.exists():
        sys.exit(f"{run_dir} exists: a learning run starts fresh; pick another --out")
    out.mkdir(parents=True, exist_ok=True)
    data = yaml.safe_load(args.config.read_text()) or {}
    data.setdefault("trainer", {})["iterations"] = 10**8  # the wall-clock budget ends it
    data["trainer"]["keep_checkpoints"] = 10**6  # all of them, for time-to-walk
    apply_settings(data, args.set)
    if args.init is not None:  # the learner resumes from its copy; levels start fresh
        (run_dir / "checkpoints").mkdir(parents=True)
        shutil.copy(args.init, run_dir / "checkpoints" / args.init.name)
    config = out / "config.yaml"
    config.write_text(yaml.safe_dump(data))
    cmd = [sys.executable, "-m", "services.cluster", "--config", str(config), "--actors",
           str(args.actors), "--run-dir", str(run_dir), "--port", str(args.port),
           "--metrics-base", str(args.metrics_base)]  # fmt: skip
    load = os.getloadavg()[0]
    with (out / "cluster.log").open("wb") as log:
        cluster = subprocess.Popen(cmd, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)
    rec = Recorder(args.metrics_base, args.actors, args.window * 60)
    t0 = time.monotonic()
    print(
        f"learning run: {args.config.name}, {args.actors} actors, {args.minutes:g} min, "
        f"load average before {load:.2f}; samples every {args.interval:g} s into {out}"
    )
    try:
        while (wall := time.monotonic() - t0) < args.minutes * 60:
            if cluster.poll() is not None:
                sys.exit(f"the cluster exited ({cluster.returncode}); see {out / 'cluster.log'}")
            time.sleep(min(args.interval, max(args.minutes * 60 - wall, 0.1)))
            rows = rec.sample(time.monotonic() - t0, TRAIN_TASKS)
            write_csv(rec.rows, out / "learning.csv")
            print(f"{rows[0]['wall_s'] / 60:5.1f} min | {rows[0]['env_steps'] / 1e6:6.2f} M "
                  "env-steps | " + "  ".join(
                      f"{r['terrain']} L{r['level_mean']:.1f} s{r['success_rate']:.2f} "
                      f"f{r['failure_rate']:.2f}" for r in rows), flush=True)  # fmt: skip
    finally:
        cluster.send_signal(signal.SIGINT)
        cluster.wait(120)
    title = f"{args.config.name}, {args.actors} actors, {args.minutes:g} min"
    plot([rec.rows], TRAIN_TASKS, out / "learning.png", title)
    if args.eval_episodes > 0:
        post(out, config, args.eval_episodes)


if __name__ == "__main__":
    main()
