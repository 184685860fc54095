"""Throughput in containers against processes: the compose cluster against the same cluster
as processes (``python -m services.cluster``), same config, same number of actors, the
sides taking turns on this machine.

    python benchmarks/bench_compose.py [--minutes 4] [--warmup 1.5] [--actors 2] [--rounds 3]
        [--debian] [--threads-only] [--unplanned]

Sides: (p) the processes, whose launcher sets each one's torch threads and, in the
overlapped mode, its cores by the core plan (``services/cluster/cores.py``); (c) compose
with the plan's threads and, in the overlapped mode, its disjoint cores (``cpuset``: the
override that ``python -m services.cluster.cores`` prints); with ``--threads-only`` also
(t) compose with the plan's threads alone (``CTS_THREADS`` of the learner and the actors,
no cores); with ``--unplanned`` also (u) compose as ``compose.yaml`` alone runs it (each
service's default threads, no cores). They run in rounds, in turn (pc, cp, ...), so that
the machine's drift does not enter the ratios.
Each side: env-steps/s into the learner's updates (``learner_env_steps_total``, read from
the learner's own endpoint; in compose from inside its container) between the end of the
warm-up and ``--minutes`` later. All run on mutual TLS; compose without Prometheus and
Grafana, which the processes side does not run either. ``--debian`` builds on the Debian
base image (``compose.debian.yaml``; ``deploy/images/build-debian-base`` first), for
machines without an image registry. Needs Docker with Compose v2 and ``deploy/wheelhouse``
(``deploy/images/build-wheelhouse``). It prints each round and the ratios to the processes
of the same round: median and range.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import secrets
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_cluster import free_port, scrape

from cts.config import load_config
from services.cluster.cores import CorePlan, compose_override, core_plan

ROOT = Path(__file__).resolve().parents[1]
COMPOSE_DIR = ROOT / "deploy" / "compose"
STEPS = "learner_env_steps_total"


def measure(read: Callable[[], float], t0: float, warmup_s: float, window_s: float
            ) -> tuple[float, float]:  # fmt: skip
    """(env-steps/s of ``read()`` (a counter, nan while unreachable) over ``window_s`` after
    ``warmup_s`` of training, seconds from ``t0`` to its first env-steps: the first
    update's)."""
    end = time.monotonic() + 900
    while not read() > 0:
        if time.monotonic() > end:
            raise RuntimeError("no env-steps after 15 min")
        time.sleep(0.5)
    first = time.monotonic() - t0
    time.sleep(warmup_s)
    t1, n0 = time.monotonic(), read()
    time.sleep(window_s)
    rate = (read() - n0) / (time.monotonic() - t1)
    if not rate > 0:
        raise RuntimeError(f"no env-steps/s measured ({rate})")
    return rate, first


def run_processes(config: str, actors: int, warmup_s: float, window_s: float
                  ) -> tuple[float, float]:  # fmt: skip
    """``measure`` of the cluster as ``python -m services.cluster`` runs it."""
    port = free_port()
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.monotonic()
        p = subprocess.Popen(
            [sys.executable, "-m", "services.cluster", "--config", config, "--actors",
             str(actors), "--run-dir", tmp, "--port", str(free_port()),
             "--metrics-base", str(port)],
            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )  # fmt: skip
        try:
            return measure(lambda: scrape(port, STEPS), t0, warmup_s, window_s)
        finally:
            p.send_signal(signal.SIGINT)
            p.wait(120)


def run_compose(config: str, actors: int, warmup_s: float, window_s: float, debian: bool,
                plan: CorePlan | None) -> float:  # fmt: skip
    """Env-steps/s of the compose cluster, with ``plan``'s override (None: without one)."""
    with tempfile.TemporaryDirectory() as tmp:
        from common.credentials import make_credentials

        env = dict(
            os.environ, COMPOSE_PROJECT_NAME=f"cts-moe-bench-{os.getpid()}", CTS_CONFIG=config,
            CTS_CREDENTIALS_DIR=str(make_credentials(
                Path(tmp) / "credentials", actors=[f"actor-{i}" for i in range(actors)])),
            CTS_ROUTER_PORT=str(free_port()),
            GRAFANA_ADMIN_PASSWORD=secrets.token_hex(16),
        )  # fmt: skip
        files = compose_files(debian)
        if plan is not None:
            override = Path(tmp) / "cores.yaml"
            override.write_text(compose_override(plan))
            files += ["-f", str(override)]

        def compose(*args: str) -> None:
            subprocess.run(["docker", "compose", *files, *args], cwd=COMPOSE_DIR, env=env,
                           check=True, capture_output=True)  # fmt: skip

        def read() -> float:
            """The learner's counter, from its own endpoint inside its container."""
            get = (
                "import urllib.request as u; print(u.urlopen("
                "'http://127.0.0.1:9100/metrics', timeout=5).read().decode())"
            )
            p = subprocess.run(
                ["docker", "compose", *files, "exec", "-T", "learner", "python", "-c", get],
                cwd=COMPOSE_DIR, env=env, capture_output=True, text=True,
            )  # fmt: skip
            if p.returncode != 0:
                return float("nan")
            return sum(
                float(line.rsplit(" ", 1)[1])
                for line in p.stdout.splitlines()
                if line.startswith(STEPS + "{")
            )

        try:
            t0 = time.monotonic()
            compose("up", "-d", "--scale", f"actor={actors}", "router", "learner", "curriculum",
                    "actor")  # fmt: skip
            return measure(read, t0, warmup_s, window_s)[0]
        finally:
            compose("down", "-v")


def compose_files(debian: bool) -> list[str]:
    return ["-f", "compose.yaml"] + (["-f", "compose.debian.yaml"] if debian else [])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="configs/compact_cpu.yaml")
    ap.add_argument("--actors", type=int, default=2)
    ap.add_argument("--minutes", type=float, default=4.0, help="measured window per side")
    ap.add_argument("--warmup", type=float, default=1.5, help="minutes of training first")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--debian", action="store_true", help="the Debian images")
    ap.add_argument(
        "--threads-only",
        action="store_true",
        help="also compose with the plan's threads but not its cores",
    )
    ap.add_argument("--unplanned", action="store_true", help="also compose without the plan")
    args = ap.parse_args()
    warmup, window = args.warmup * 60, args.minutes * 60
    cfg = load_config(args.config)
    plan = core_plan(sorted(os.sched_getaffinity(0)), args.actors, cfg.cluster.max_policy_lag == 0)
    threads_only = dataclasses.replace(plan, learner_cpus=None, actor_cpus=None)
    sides = {
        "processes": lambda: run_processes(args.config, args.actors, warmup, window)[0],
        "compose, threads and cores": lambda: run_compose(args.config, args.actors, warmup,
                                                          window, args.debian, plan),
    }  # fmt: skip
    if args.threads_only:
        sides["compose, plan's threads"] = lambda: run_compose(
            args.config, args.actors, warmup, window, args.debian, threads_only
        )
    if args.unplanned:
        sides["compose, no plan"] = lambda: run_compose(
            args.config, args.actors, warmup, window, args.debian, None
        )
    print(f"config {args.config}, {args.actors} actors, {os.cpu_count()} cores, load average "
          f"{os.getloadavg()[0]:.2f}; {args.warmup:g} min warm-up, {args.minutes:g} min "
          f"measured per side, {args.rounds} rounds; core plan {plan}")  # fmt: skip
    build = subprocess.run(["docker", "compose", *compose_files(args.debian), "build"],
                           cwd=COMPOSE_DIR, env=dict(os.environ, GRAFANA_ADMIN_PASSWORD="unused"),
                           capture_output=True, text=True)  # fmt: skip
    if build.returncode != 0:
        sys.exit(f"docker compose build failed:\n{build.stdout[-3000:]}\n{build.stderr[-3000:]}")
    rates: dict[str, list[float]] = {name: [] for name in sides}
    for r in range(args.rounds):
        order = list(sides) if r % 2 == 0 else list(reversed(sides))
        for name in order:
            rates[name].append(sides[name]())
        print(f"round {r + 1} ({', '.join(order)}): " + "; ".join(
            f"{n} {rates[n][-1]:,.0f}" for n in sides) + " env-steps/s", flush=True)  # fmt: skip
    procs = rates["processes"]
    for name in sides:
        ratios = [x / p for x, p in zip(rates[name], procs, strict=True)]
        print(f"{name:20s} {statistics.median(rates[name]):8,.0f} env-steps/s (median)   "
              f"/ processes: {statistics.median(ratios):.2f} "
              f"({min(ratios):.2f}-{max(ratios):.2f})")  # fmt: skip


if __name__ == "__main__":
    main()
