"""A whole local cluster in one command: ``python -m services.cluster --actors 2``.

Starts a Zenoh router, the learner, the curriculum service and N actors as separate
processes on this machine, all on mutual TLS with the run's credentials
(``<run-dir>/credentials``, made on the first start, with an identity of its own for each
actor; ``--insecure``: plain TCP). Their logs
go to ``<run-dir>/logs/``; ``cores.core_plan`` shares the cores among them: torch threads
per process and, when the learner and the actors work at once, disjoint cores. It prints
one line per learner iteration (iteration, samples/s, mean reward, actors, curriculum level
per terrain) and stops everything on Ctrl-C: actors first, then the learner (which writes
a checkpoint), the curriculum service (which saves its state) and the router. Run it again
with the same run folder and training continues where it stopped.

When the learner has done the run's iterations, the launcher evaluates the last checkpoint
by the paper's protocol through the deployable student path (every training terrain,
levels 0-1, v_x 0.5 / 0.75 / 1.0 m/s, ``--evaluation-episodes`` each; 0 skips it), prints
its tables of tracking error and success, and writes a GIF of the policy walking on flat
ground (``<run-dir>/eval/``).
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from common.channels import CURRICULUM_SUMMARY, PROGRESS
from common.credentials import (
    Credentials,
    CredentialsError,
    ensure_actors,
    has_credentials,
    make_credentials,
)
from common.keys import Keys
from common.messages import CurriculumSummary, Progress
from common.transport import open_client
from common.wire import DecodeError, decode
from cts.config import load_config, make_config
from cts.storage.checkpoint import list_checkpoints
from evaluation.protocol import SEEN_TERRAINS
from services.cluster.cores import core_plan

STOP_TIMEOUT_S = 20.0


class Cluster:
    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        self.cfg = load_config(args.config) if args.config else make_config()
        self.run_dir = Path(args.run_dir or Path(self.cfg.trainer.log_dir) / self.cfg.name)
        self.logs = self.run_dir / "logs"
        creds = Path(args.credentials or self.run_dir / "credentials")
        self.creds_dir = None if args.insecure else creds
        scheme = "tcp" if args.insecure else "tls"
        self.router = f"{scheme}/127.0.0.1:{args.port}"
        self.procs: dict[str, subprocess.Popen] = {}
        self.summary: CurriculumSummary | None = None
        self.stop = threading.Event()
        self.completed = False  # the learner stopped by itself: the run's iterations are done
        self.iterations_seen = 0  # learner iterations reported while this launcher watched

    def _spawn(
        self, name: str, module: str, *extra: str, cpus: tuple[int, ...] | None = None
    ) -> None:
        """Start ``python -m module extra...``, on ``cpus`` only when given (its threads,
        all made after this, inherit the affinity)."""
        self.logs.mkdir(parents=True, exist_ok=True)
        cmd = [sys.executable, "-m", module, *extra]
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        with open(self.logs / f"{name}.log", "ab") as log:  # the child keeps its own handle
            # a session of its own: Ctrl-C reaches the launcher only, which stops the
            # services in order
            self.procs[name] = subprocess.Popen(
                cmd, stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True
            )
        if cpus is not None:
            try:
                os.sched_setaffinity(self.procs[name].pid, cpus)
            except ProcessLookupError:  # it exited at once: ``watch`` reports it
                pass

    def security(self) -> list[str]:
        """The services' security flags; makes the run's credentials on first use."""
        if self.creds_dir is None:
            return ["--insecure"]
        names = [f"actor-{i}" for i in range(self.args.actors)]
        if not has_credentials(self.creds_dir):
            make_credentials(self.creds_dir, actors=names)
            print(f"made the run's credentials in {self.creds_dir}", flush=True)
        elif added := ensure_actors(self.creds_dir, names):
            print(f"issued actor identities {', '.join(added)}", flush=True)
        return ["--credentials", str(self.creds_dir)]

    def start(self) -> None:
        a, cfg, base = self.args, self.args.config, self.args.metrics_base
        config = ["--config", str(cfg)] if cfg else []
        security = self.security()
        self._spawn("router", "services.router", "--listen", self.router, *security)
        time.sleep(0.5)
        common = [*config, "--run-dir", str(self.run_dir), "--router", self.router, *security]
        cpus = sorted(os.sched_getaffinity(0))
        plan = core_plan(cpus, a.actors, self.cfg.cluster.max_policy_lag == 0)
        learner_threads, threads = plan.learner_threads, plan.actor_threads
        iterations = ["--iterations", str(a.iterations)] if a.iterations else []
        self._spawn(
            "learner",
            "services.learner",
            *common,
            *iterations,
            "--metrics-port",
            str(base),
            "--threads",
            str(learner_threads),
            cpus=plan.learner_cpus,
        )
        self._spawn("curriculum", "services.curriculum", *common, "--metrics-port", str(base + 1))
        for i in range(a.actors):
            self._spawn(
                f"actor-{i}",
                "services.actor",
                "--threads",
                str(threads),
                "--run",
                self.cfg.name,
                "--id",
                f"actor-{i}",
                "--router",
                self.router,
                "--metrics-port",
                str(base + 2 + i),
                *security,
                cpus=plan.actor_cpus,
            )
        print(
            f"cluster {self.cfg.name}: router {self.router}, learner, curriculum, "
            f"{a.actors} actors; logs in {self.logs}; metrics on ports {base}-"
            f"{base + 1 + a.actors}; Ctrl-C stops",
            flush=True,
        )

    def watch(self) -> None:
        keys = Keys(self.cfg.name)
        creds = None if self.creds_dir is None else Credentials.load(self.creds_dir, "observer")
        session = open_client(self.router, creds, stop=self.stop.is_set)
        limit = self.cfg.cluster.max_message_bytes

        def on_progress(sample) -> None:
            try:
                p, _ = decode(sample.payload.to_bytes(), PROGRESS, limit)
            except DecodeError:
                return
            self.iterations_seen += 1
            print(self._line(p), flush=True)

        def on_summary(sample) -> None:
            try:
                self.summary, _ = decode(sample.payload.to_bytes(), CURRICULUM_SUMMARY, limit)
            except DecodeError:
                return

        subs = [
            session.declare_subscriber(keys.progress, on_progress),
            session.declare_subscriber(keys.curriculum_summary, on_summary),
        ]
        try:
            while not self.stop.wait(1.0):
                self._check_children()
        finally:
            for s in subs:
                s.undeclare()
            session.close()

    def _line(self, p: Progress) -> str:
        levels = ""
        if self.summary is not None:
            levels = " | level " + " ".join(
                f"{t} {v:.1f}" for t, v in self.summary.mean_level.items()
            )
        return (
            f"it {p.iteration:5d} | {p.samples_per_s:7,.0f} samples/s | reward/step "
            f"{p.mean_reward:+.4f} | episodes {p.episodes:3d} | actors "
            f"{len(p.actors)}{levels}"
        )

    def _check_children(self) -> None:
        for name, proc in list(self.procs.items()):
            code = proc.poll()
            if code is None:
                continue
            del self.procs[name]
            if name == "learner" and code == 0:  # it stops on its own only when complete
                self.completed = True
                print(self.complete_message(), flush=True)
            else:
                log = self.logs / f"{name}.log"
                print(f"{name} exited with code {code} (log: {log})", flush=True)
            if not name.startswith("actor"):
                self.stop.set()  # the cluster cannot go on without it

    def complete_message(self) -> str:
        """What the console says when the learner has done the run's iterations."""
        done = self.args.iterations or self.cfg.trainer.iterations
        return (
            f"run {self.cfg.name} is complete: the learner has done its {done} iterations "
            f"(trainer.iterations); to train on: ./scripts/cluster --iterations {2 * done} "
            "(with the same --config and run folder)"
        )

    def shutdown(self) -> None:
        actors = [n for n in self.procs if n.startswith("actor")]
        for group in (actors, ["learner"], ["curriculum"], ["router"]):
            group = [n for n in group if n in self.procs]
            for name in group:
                self.procs[name].send_signal(signal.SIGTERM)
            for name in group:
                try:
                    self.procs[name].wait(STOP_TIMEOUT_S)
                except subprocess.TimeoutExpired:
                    self.procs[name].kill()
                    self.procs[name].wait()
        print("cluster stopped", flush=True)

    def evaluate_last_checkpoint(self, episodes: int) -> None:
        """The protocol's tables and a GIF of the newest checkpoint, printed and in
        ``<run-dir>/eval/``; says where they are, or what failed."""
        checkpoints = list_checkpoints(self.run_dir / "checkpoints")
        out = self.run_dir / "eval"
        if not checkpoints:
            print("no checkpoint to evaluate", flush=True)
            return
        if self.iterations_seen == 0:  # a complete run started again: evaluated already
            print(f"the last checkpoint's evaluation is in {out}", flush=True)
            return
        last = checkpoints[-1]
        config = ["--config", str(self.args.config)] if self.args.config else []
        print(f"evaluating {last} (student path, levels 0-1, {episodes} episodes per "
              f"terrain, level and command)", flush=True)  # fmt: skip
        py = [sys.executable, "-m"]
        steps = {
            "evaluation": [*py, "evaluation", *config, "--out", str(out), "--checkpoint",
                           f"{self.cfg.name}={last}", "--terrains", *SEEN_TERRAINS,
                           "--levels", "0", "1", "--episodes", str(episodes)],
            "GIF": [*py, "evaluation.video", *config, "--checkpoint", str(last), "--terrain",
                    "flat", "--level", "0", "--out", str(out / "walk_flat.gif")],
        }  # fmt: skip
        for name, cmd in steps.items():
            code = subprocess.run(cmd, check=False).returncode
            if code != 0:
                print(f"the {name} failed (exit code {code}): {' '.join(cmd)}", flush=True)
                return
        print(f"evaluation tables and figures in {out}", flush=True)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, help="YAML overrides (default: the paper's run)")
    parser.add_argument("--actors", type=int, default=2, help="at least 1")
    parser.add_argument("--run-dir", type=Path, help="default: <trainer.log_dir>/<name>")
    parser.add_argument("--port", type=int, default=7447, help="router port on 127.0.0.1")
    parser.add_argument(
        "--iterations",
        type=int,
        help="train until this iteration (default: the config's trainer.iterations); a "
        "complete run started again with more goes on from its checkpoint",
    )
    parser.add_argument(
        "--credentials",
        type=Path,
        help="the cluster's credentials folder (default <run-dir>/credentials, made if missing)",
    )
    parser.add_argument(
        "--insecure", action="store_true", help="plain TCP, no TLS and no authentication"
    )
    parser.add_argument(
        "--evaluation-episodes",
        type=int,
        default=2,
        help="when the run completes: protocol episodes per terrain, level and command of "
        "the last checkpoint's evaluation (0: none)",
    )
    parser.add_argument(
        "--metrics-base",
        type=int,
        default=9100,
        help="learner's Prometheus port; curriculum +1, actor i +2+i",
    )
    args = parser.parse_args(argv)
    if args.actors < 1:
        parser.error(f"--actors must be at least 1, got {args.actors}")
    if args.iterations is not None and args.iterations < 1:
        parser.error(f"--iterations must be at least 1, got {args.iterations}")
    cluster = Cluster(args)
    try:
        cluster.security()  # the run's credentials, before anything starts
    except CredentialsError as err:
        parser.error(f"credentials: {err}")
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: cluster.stop.set())
    try:
        cluster.start()
        cluster.watch()
    except ConnectionError:
        pass  # stopped before the router answered
    finally:
        cluster.shutdown()
    if cluster.completed and args.evaluation_episodes > 0:
        cluster.evaluate_last_checkpoint(args.evaluation_episodes)


if __name__ == "__main__":
    main()
