"""The local cluster (1 actor + learner over Zenoh) against the in-process trainer, taking turns.

    python benchmarks/bench_cluster.py [--config configs/compact_cpu.yaml] [--iterations 8]
        [--rounds 3]

All run the same config: the actor has the in-process trainer's envs, and the learner's
batch is one actor chunk (``envs x steps_per_env`` env-steps), so all do the same work per
iteration.
  (a) in-process: ``Trainer.train`` (collect, then update, in one process);
  (b) cluster, hand-off (``cluster.max_policy_lag: 0``): router, learner, curriculum
      service and one actor as separate processes; the actor waits while the learner
      updates, and each uses every core in its turn;
  (c) cluster, overlapped (``max_policy_lag: 4``): the same, but the actor collects its
      next chunk while the learner updates, each on its own half of the cores.
Torch threads per process, and in the overlapped mode the disjoint cores they are pinned
to, are the local cluster's (``services/cluster/cores.py``).
Cluster rates are env-steps/s delivered into the learner's updates over ``--iterations``
iterations after two warm-up iterations, read from the services' Prometheus endpoints.
Also from the actor's endpoint: the share of its wall time spent encoding and publishing
rollouts, message bytes per env-step, and the time from the learner publishing weights to
the actor's first step with them (the last swap, sampled once per second), and from the
learner's: its update seconds, beside the in-process trainer's time outside collection.
The three sides take turns for ``--rounds`` rounds (abc, cba, ...), so that the machine's
drift over minutes falls on all of them; it prints each round's ratios and the median and
range over the rounds. And each process's CPU use, sampled every 0.1 s from ``/proc``:
the cores each of them used while the learner was busy (at least three quarters of its
threads' cores in a sample, that is, while it updated), so that what runs beside the
update on the same cores shows. The overlapped bound: with the learner and the actor each
on cores of their own, an iteration takes at least the slower of the learner's update and
the actor's collection (its last chunk's env-steps/s, sampled), so the in-process iteration
over that bounds (c)'s ratio. It splits the hand-off's iteration into the actor's
collection, the learner's update and the rest (the hand-off chain), beside the in-process
one's collection and update. The services log to files in each run's temporary folder: a
run that fails prints their tails, and the actor's notes of published weights it used
more than ``SLOW_WEIGHTS_S`` after the learner published them are printed.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import math
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from pathlib import Path

import yaml

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.actor.service import SLOW_WEIGHTS_S
from services.cluster.cores import CorePlan, core_plan


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def scrape(port: int, name: str) -> float:
    """Sum of a metric's samples on a local endpoint (nan when unreachable)."""
    from prometheus_client.parser import text_string_to_metric_families

    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5) as r:
            text = r.read().decode()
    except OSError:
        return float("nan")
    return sum(
        s.value for f in text_string_to_metric_families(text) for s in f.samples if s.name == name
    )


class CpuSampler:
    """Cores used by each named process (user + system time of all its threads, from
    ``/proc/<pid>/stat``) in every ``period_s`` sample, on a thread of its own."""

    def __init__(self, pids: dict[str, int], period_s: float = 0.1) -> None:
        self.pids, self.period_s = pids, period_s
        self.samples: list[dict[str, float]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    @staticmethod
    def _seconds(pid: int) -> float:
        try:
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            return float("nan")
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")

    def _read(self) -> tuple[float, dict[str, float]]:
        return time.perf_counter(), {n: self._seconds(p) for n, p in self.pids.items()}

    def _run(self) -> None:
        t0, prev = self._read()
        while not self._stop.wait(self.period_s):
            t1, now = self._read()
            self.samples.append({n: (now[n] - prev[n]) / (t1 - t0) for n in self.pids})
            t0, prev = t1, now

    def start(self) -> CpuSampler:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()

    def while_busy(self, name: str, cores: float) -> tuple[int, dict[str, float]]:
        """(number of samples, mean cores of each process) over the samples in which
        ``name`` used at least ``cores``."""
        busy = [s for s in self.samples if s[name] >= cores]
        return len(busy), {n: statistics.fmean(s[n] for s in busy) if busy else float("nan")
                           for n in self.pids}  # fmt: skip


def run_in_process(cfg, iterations: int) -> tuple[float, float, float]:
    """Env-steps/s, and the mean seconds per iteration in collection and outside it (the
    update)."""
    from cts.runners.inprocess import Trainer

    with tempfile.TemporaryDirectory() as tmp, contextlib.redirect_stdout(io.StringIO()):
        tr = Trainer(cfg, Path(tmp), resume=False)
        tr.train(2)  # warm-up
        t0 = time.perf_counter()
        history = tr.train(iterations)
        wall = time.perf_counter() - t0
    collect = sum(it.info.seconds for it in history)
    rate = iterations * cfg.env.num_envs * cfg.trainer.steps_per_env / wall
    return rate, collect / iterations, (wall - collect) / iterations


def run_cluster(config: Path, iterations: int, plan: CorePlan, secure: bool = True) -> dict:
    """One cluster run with ``plan``'s threads and cores, as the launcher runs it;
    ``secure``: mutual TLS and access control (the default), else ``--insecure`` plain
    TCP."""
    threads = (plan.learner_threads, plan.actor_threads)
    cpus = {"services.learner": plan.learner_cpus, "services.actor": plan.actor_cpus}
    from cts.config import load_config

    cfg = load_config(config)
    chunk_steps = cfg.env.num_envs * cfg.trainer.steps_per_env
    from common.credentials import make_credentials

    router = f"{'tls' if secure else 'tcp'}/127.0.0.1:{free_port()}"
    ports = {"learner": free_port(), "curriculum": free_port(), "actor": free_port()}
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    procs = []
    with tempfile.TemporaryDirectory() as tmp:
        security = ["--insecure"]
        if secure:
            creds = make_credentials(Path(tmp) / "credentials", actors=["bench"])
            security = ["--credentials", str(creds)]
        common = ["--config", str(config), "--run-dir", tmp, "--router", router, *security]
        cmds = [
            ["services.router", "--listen", router, *security],
            [
                "services.learner",
                *common,
                "--metrics-port",
                str(ports["learner"]),
                "--threads",
                str(threads[0]),
            ],
            ["services.curriculum", *common, "--metrics-port", str(ports["curriculum"])],
            [
                "services.actor",
                "--run",
                cfg.name,
                "--id",
                "bench",
                "--router",
                router,
                "--metrics-port",
                str(ports["actor"]),
                "--threads",
                str(threads[1]),
                *security,
            ],
        ]
        logs = Path(tmp) / "logs"
        logs.mkdir()
        try:
            for module, *args in cmds:
                with (logs / f"{module}.log").open("wb") as log:
                    argv = [sys.executable, "-m", module, *args]
                    procs.append(subprocess.Popen(argv, env=env, stdout=log, stderr=log))
                if cpus.get(module) is not None:
                    os.sched_setaffinity(procs[-1].pid, cpus[module])
                time.sleep(0.3)
            lp, ap = ports["learner"], ports["actor"]

            def wait_iteration(n: int) -> None:
                while not scrape(lp, "learner_iteration") >= n:
                    if any(p.poll() is not None for p in procs):
                        tails = "".join(
                            f"\n--- {f.name}\n" + "\n".join(f.read_text().splitlines()[-15:])
                            for f in sorted(logs.glob("*.log"))
                        )
                        raise RuntimeError(f"a cluster process exited; the logs' tails:{tails}")
                    time.sleep(0.05)

            wait_iteration(2)
            roles = ("router", "learner", "curriculum", "actor")
            pids = {r: p.pid for r, p in zip(roles, procs, strict=True)}
            sampler = CpuSampler({**pids, "benchmark": os.getpid()}).start()
            names = (
                "learner_env_steps_total",
                "actor_publish_seconds_total",
                "actor_rollout_bytes_total",
                "actor_env_steps_total",
            )
            t0 = time.perf_counter()
            start = {n: scrape(lp if n.startswith("learner") else ap, n) for n in names}
            delays, updates, collect_rates = [], [], []
            while scrape(lp, "learner_iteration") < 2 + iterations:
                delays.append(scrape(ap, "actor_weights_delay_seconds"))
                updates.append(scrape(lp, "learner_update_seconds"))
                collect_rates.append(scrape(ap, "actor_env_steps_per_second"))
                time.sleep(1.0)
            wait_iteration(2 + iterations)
            wall = time.perf_counter() - t0
            end = {n: scrape(lp if n.startswith("learner") else ap, n) for n in names}
            sampler.stop()
        finally:
            for p in reversed(procs):
                p.terminate()
            for p in procs:
                try:
                    p.wait(30)
                except subprocess.TimeoutExpired:
                    p.kill()
        # the actor logs weights it used more than a second after the learner made them
        actor_log = (logs / "services.actor.log").read_text(errors="replace")
        late = [line for line in actor_log.splitlines() if "after the learner published" in line]
    d = {n: end[n] - start[n] for n in names}
    return {
        "rate": d["learner_env_steps_total"] / wall,
        "publish_share": d["actor_publish_seconds_total"] / wall,
        "bytes_per_step": d["actor_rollout_bytes_total"] / max(d["actor_env_steps_total"], 1),
        "weights_delay": [x for x in delays if x == x],
        "update_s": statistics.median(x for x in updates if x == x),
        # the actor's seconds per chunk (its last chunk's env-steps/s, sampled)
        "collect_s": chunk_steps
        / statistics.median([x for x in collect_rates if x > 0] or [math.nan]),
        "while_updating": sampler.while_busy("learner", 0.75 * threads[0]),
        "late_weights": late,
    }


def cluster_config(config: Path, lag: int, chunk: int, tmp: Path) -> Path:
    """``config`` with one chunk a batch and ``max_policy_lag`` = ``lag``, written to tmp."""
    data = yaml.safe_load(config.read_text()) or {}
    cluster = data.setdefault("cluster", {})
    cluster["learner_batch_env_steps"] = chunk  # one chunk a batch
    cluster["max_policy_lag"] = lag
    path = tmp / f"bench-lag{lag}.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, default=Path("configs/compact_cpu.yaml"))
    parser.add_argument("--iterations", type=int, default=8)
    parser.add_argument("--rounds", type=int, default=3, help="of all three sides, in turn")
    args = parser.parse_args()
    from cts.config import load_config

    cfg = load_config(args.config)
    chunk = cfg.env.num_envs * cfg.trainer.steps_per_env
    modes = {"hand-off": 0, "overlapped": 4}
    cpus = sorted(os.sched_getaffinity(0))
    cores = len(cpus)
    plans = {m: core_plan(cpus, 1, handoff=lag == 0) for m, lag in modes.items()}
    sides = ["in-process", *modes]
    runs: dict[str, list[dict]] = {side: [] for side in sides}
    with tempfile.TemporaryDirectory() as tmp:
        configs = {m: cluster_config(args.config, lag, chunk, Path(tmp))
                   for m, lag in modes.items()}  # fmt: skip
        for r in range(args.rounds):
            order = sides if r % 2 == 0 else sides[::-1]
            for side in order:
                if side == "in-process":
                    rate, collect_s, update_s = run_in_process(cfg, args.iterations)
                    runs[side].append({"rate": rate, "collect_s": collect_s, "update_s": update_s})
                else:
                    runs[side].append(run_cluster(configs[side], args.iterations, plans[side]))
            ratios = ", ".join(
                f"{m} {runs[m][-1]['rate'] / runs['in-process'][-1]['rate']:.2f}" for m in modes
            )
            rate = runs["in-process"][-1]["rate"]
            print(f"round {r + 1} ({', '.join(order)}): in-process {rate:,.0f} env-steps/s; "
                  f"{ratios}", flush=True)  # fmt: skip
    print(
        f"{args.config}: {cfg.env.num_envs} envs x {cfg.trainer.steps_per_env} steps per "
        f"iteration, {args.iterations} timed iterations, {args.rounds} rounds, {cores} cores"
    )
    base = [r["rate"] for r in runs["in-process"]]
    print(f"{'run':<52}{'env-steps/s':>12}{'vs in-process, median (min-max)':>34}")
    print(f"{'(a) in-process trainer':<52}{statistics.median(base):>12,.0f}")
    for letter, m in zip("bc", modes, strict=True):
        label = (f"({letter}) cluster {m}, threads learner {plans[m].learner_threads} actor "
                 f"{plans[m].actor_threads}")  # fmt: skip
        rates = [r["rate"] for r in runs[m]]
        ratio = [x / b for x, b in zip(rates, base, strict=True)]
        print(f"{label:<52}{statistics.median(rates):>12,.0f}"
              f"{statistics.median(ratio):>20.2f} ({min(ratio):.2f}-{max(ratio):.2f})")  # fmt: skip
    # overlapped, the learner and the actor each on a core of its own: an iteration takes
    # the slower of the two, so the in-process iteration over that bounds the ratio
    bound = [(chunk / b) / max(r["update_s"], r["collect_s"])
             for r, b in zip(runs["overlapped"], base, strict=True)]  # fmt: skip
    print(
        f"overlapped bound: in-process iteration s / max(learner update s, actor collect s) "
        f"= {statistics.median(bound):.2f} ({min(bound):.2f}-{max(bound):.2f}); actor "
        f"collect s {statistics.median(r['collect_s'] for r in runs['overlapped']):.2f}"
    )
    # hand-off: one serial chain per iteration, the actor's collection, then the learner's
    # update, and what is left of the iteration is the hand-off (chunk and weights on the
    # wire, decoding, checks, batch assembly, swapping the weights in)
    for side in ("in-process", "hand-off"):
        it = statistics.median(chunk / r["rate"] for r in runs[side])
        col = statistics.median(r["collect_s"] for r in runs[side])
        upd = statistics.median(r["update_s"] for r in runs[side])
        print(f"{side} iteration s, median over rounds: {it:.2f} = collect {col:.2f} + update "
              f"{upd:.2f} + rest {it - col - upd:.2f}")  # fmt: skip
    updates = {side: statistics.median(r["update_s"] for r in runs[side]) for side in sides}
    print(
        "update seconds, median over rounds: "
        + "; ".join(f"{side} {u:.2f}" for side, u in updates.items())
        + " (in-process: iteration time outside collection; cluster: learner_update_seconds,"
        " median of 1 s samples)"
    )
    for m in modes:
        last = runs[m][-1]
        delays = [d for r in runs[m] for d in r["weights_delay"]]
        delay = (
            f"median {statistics.median(delays) * 1e3:.0f} ms, max {max(delays) * 1e3:.0f} ms"
            if delays
            else "not sampled"
        )
        publish = statistics.median(r["publish_share"] for r in runs[m])
        print(
            f"{m}: actor encoding + publishing {publish:.1%} of its wall time; "
            f"{last['bytes_per_step']:,.0f} bytes per env-step; weights "
            f"published -> in use: {delay}"
        )
        late = [line for r in runs[m] for line in r["late_weights"]]
        print(f"{m}: weights in use more than {SLOW_WEIGHTS_S:g} s after publishing: "
              f"{len(late)}"
              + "".join(f"\n  {line}" for line in late))  # fmt: skip
        count, cores_of = last["while_updating"]
        print(
            f"{m}: cores used while the learner updated (last round, {count} samples of 0.1 s): "
            + ", ".join(f"{n} {c:.2f}" for n, c in cores_of.items())
        )


if __name__ == "__main__":
    main()
