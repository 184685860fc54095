"""Where the main job's time goes: each process's wall time by what it does, and its cores.

    python benchmarks/bench_time_shares.py [--config configs/compact_cpu.yaml] [--actors 2]
        [--warmup 60] [--seconds 120] [--rate 50] [--out runs/time-shares]
        [--set cluster.max_policy_lag=0 ...]

Runs the README's main job (``python -m services.cluster``: router, learner, curriculum
service and ``--actors`` actors; ``--set PATH=VALUE`` changes one config field) on a fresh
run folder and, after ``--warmup`` seconds, samples every Python thread of every process
with py-spy (the dev extra; Python 3.11 or newer, for its ``Class.method`` names) at
``--rate`` Hz for ``--seconds``, without pausing them (``--nonblocking``). Each sample of a
main thread goes into one bucket (``BUCKETS``, by the functions on its stack):
- physics: MuJoCo's ``mj_step`` and the actuator model of every substep (``_simulate``);
- depth rendering (``_update_depth``);
- policy forward: the actor's ``act`` and the action distribution;
- observation and reward: the rest of ``Go1VecEnv.step`` (observations, rewards,
  terminations, resets, commands);
- rollout assembly: the collector's own tensor work (stacking the chunk);
- taking in weights: an actor loading a new version (and decoding it, when it asked for
  it; published weights are decoded on Zenoh's threads);
- encoding and publishing: a chunk's or the outcomes' message and its ``put``, and the
  learner's weights message (its ``put`` counts as the learner's "other");
- waiting for weights or slots (actors); waiting for a batch (learner);
- batch assembly (the learner's checks and concatenation of the chunks); the update;
  reporting (the learner's metrics and TensorBoard); checkpoints; idle (blocked anywhere
  else); other (the service loops' own lines).
Each thread's CPU time comes from ``/proc`` before and after, so the table also says how
many cores each process used: on its main thread, on its other Python threads (those
py-spy saw, Zenoh's threads among them while they ran a Python callback) and on its native
threads (the rest of Zenoh's runtime, torch's intra-op team), whose stacks py-spy does not
see.

The learner's env-steps/s is measured in three windows of ``--seconds`` each, taking turns:
without py-spy, with it, without it; the ratio is py-spy's cost. It prints the table and
writes the stacks (``stacks.txt``, py-spy's raw format) and ``shares.json`` to ``--out``.
One CPU-heavy job at a time: the figures are wall-clock bound.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import signal
import statistics
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench_cluster import free_port, scrape  # noqa: E402
from cli_settings import apply_settings  # noqa: E402

# (module, function as py-spy names it, bucket, final): the deepest match on a stack wins,
# except that a final match ends the search (nothing under the update is anything else)
WAITING = "waiting for weights or slots"
BUCKETS: list[tuple[str, str, str, bool]] = [
    ("cts.algorithms.cts_ppo", "CTSPPO.update", "update", True),
    ("cts.storage.checkpoint", "save_checkpoint", "checkpoint", True),
    ("services.learner.service", "LearnerService._record", "reporting", True),
    ("services.actor.service", "ActorService._wait_for_weights", WAITING, False),
    ("services.actor.service", "ActorService._first_weights", WAITING, False),
    ("services.actor.service", "ActorService._request_slots", WAITING, False),
    ("services.actor.service", "ActorService._take_weights", "taking in weights", True),
    ("services.actor.service", "ActorService._swap_weights", "taking in weights", True),
    ("services.actor.service", "ActorService._report", "encoding and publishing", True),
    ("services.actor.service", "ActorService._publish", "encoding and publishing", False),
    ("sim.env", "Go1VecEnv.step", "observation and reward", False),
    ("sim.env", "Go1VecEnv.reset", "observation and reward", False),
    ("sim.env", "Go1VecEnv._simulate", "physics", False),
    ("sim.env", "Go1VecEnv._update_depth", "depth rendering", False),
    ("cts.runners.collector", "RolloutCollector.collect", "rollout assembly", False),
    ("cts.runners.collector", "RolloutCollector._student_part", "rollout assembly", False),
    ("cts.modules.cts_policy", "CTSPolicy.act", "policy forward", False),
    ("rsl_rl.modules", "GaussianDistribution.update", "policy forward", False),
    ("rsl_rl.modules", "GaussianDistribution.sample", "policy forward", False),
    ("rsl_rl.modules", "GaussianDistribution.log_prob", "policy forward", False),
    ("common.wire", "encode", "encoding and publishing", False),
    ("services.learner.service", "weights_message", "encoding and publishing", False),
    ("services.learner.service", "LearnerService.next_batch", "batch assembly", False),
]  # fmt: skip
# blocking calls: a stack ending in one is idle, unless a bucket above names what it waits for
WAITS = {"Event.wait", "Condition.wait", "Thread.join", "Queue.get", "Popen.wait", "Popen._wait"}
ORDER = ["physics", "depth rendering", "policy forward", "observation and reward",
         "rollout assembly", "taking in weights", "encoding and publishing",
         "waiting for weights or slots", "batch assembly", "update", "reporting", "checkpoint",
         "waiting for a batch", "idle", "other"]  # fmt: skip
LINE = re.compile(r"^(?P<stack>.*) (?P<count>\d+)$")
FRAME = re.compile(r"^(?P<func>.+?) \((?P<where>[^()]*)\)$")
THREAD = re.compile(r"^thread \((\d+)\)(?:: .*)?$")  # its native id, as /proc names it


def bucket(frames: list[str]) -> str:
    """The bucket of one stack, root first (each frame ``Qual.name (file.py:line)``)."""
    funcs = [m["func"] if (m := FRAME.match(f)) else f for f in frames]
    label = None
    for func in funcs:
        hit = next(((b, final) for _, name, b, final in BUCKETS if func == name), None)
        if hit is None:
            continue
        label = hit[0]
        if hit[1]:
            return label
    blocked = not funcs or funcs[-1] in WAITS
    if label is None:
        return "idle" if blocked else "other"
    return "waiting for a batch" if label == "batch assembly" and blocked else label


def parse_raw(text: str) -> dict[tuple[int, int], Counter]:
    """py-spy raw output (``--subprocesses --threads``) as {(pid, thread id): samples per
    bucket}; a line's process is its innermost ``process`` entry. Threads py-spy knows no
    name of (Zenoh's threads while they run a Python callback) count like the others."""
    out: dict[tuple[int, int], Counter] = {}
    for line in text.splitlines():
        if not (m := LINE.match(line)):
            continue
        parts = m["stack"].split(";")
        procs = [i for i, p in enumerate(parts) if p.startswith("process ")]
        pid = int(parts[procs[-1]][len("process ") :].partition(":")[0]) if procs else 0
        rest = parts[procs[-1] + 1 :] if procs else parts
        thread = THREAD.match(rest[0]) if rest else None
        if thread is None:
            continue
        out.setdefault((pid, int(thread[1])), Counter())[bucket(rest[1:])] += int(m["count"])
    return out


def role(cmd: str) -> str:
    """The service a command line runs (``actor-0`` for an actor)."""
    if m := re.search(r"-m services\.(\w+)", cmd):
        if m[1] == "actor" and (a := re.search(r"--id (\S+)", cmd)):
            return a[1]
        return "launcher" if m[1] == "cluster" else m[1]
    return cmd.split()[-1] if cmd else "?"


def thread_seconds(pid: int) -> dict[int, float]:
    """CPU seconds (user + system) of each thread of ``pid``, from ``/proc``."""
    out = {}
    tick = os.sysconf("SC_CLK_TCK")
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            fields = (task / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        out[int(task.name)] = (int(fields[11]) + int(fields[12])) / tick
    return out


def service_pids(launcher: int) -> dict[str, int]:
    """{role: pid} of the launcher and its children."""
    pids = {"launcher": launcher}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
            if int(fields[1]) != launcher:
                continue
            cmd = (stat.parent / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        pids[role(cmd)] = int(stat.parent.name)
    return pids


def env_steps_per_s(port: int, seconds: float) -> float:
    n0, t0 = scrape(port, "learner_env_steps_total"), time.perf_counter()
    time.sleep(seconds)
    return (scrape(port, "learner_env_steps_total") - n0) / (time.perf_counter() - t0)


def table(shares: dict, seconds: float) -> str:
    cols = [b for b in ORDER if any(s["buckets"].get(b) for s in shares.values())]
    head = ["process", "cores (main / other Python / native)", *cols]
    rows = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, s in shares.items():
        total = sum(s["buckets"].values()) or 1
        cores = s["cores"]
        rows.append("| " + " | ".join([
            name, f"{cores['all']:.2f} ({cores['main']:.2f} / {cores['python']:.2f} / "
                  f"{cores['native']:.2f})",
            *(f"{100 * s['buckets'].get(b, 0) / total:.1f}" for b in cols)]) + " |")  # fmt: skip
    return "\n".join(rows) + f"\n(main thread's wall time, %, over {seconds:g} s)"


def py_spy() -> str:
    """The py-spy of this environment (the dev extra), else the one on PATH."""
    beside = Path(sys.executable).with_name("py-spy")
    found = str(beside) if beside.exists() else shutil.which("py-spy")
    if found is None:
        sys.exit("py-spy is not installed: it is in the dev extra (./scripts/install)")
    return found


def sample(cluster: subprocess.Popen, base: int, args: argparse.Namespace, out: Path) -> dict:
    """Env-steps/s without, with and again without py-spy, each over ``--seconds``; py-spy's
    stacks into ``out/stacks.txt``; every thread's CPU seconds over py-spy's window."""
    pids = service_pids(cluster.pid)
    rates = {"without": [env_steps_per_s(base, args.seconds)]}
    with (out / "py-spy.log").open("wb") as log:
        spy = subprocess.Popen(
            [py_spy(), "record", "--pid", str(cluster.pid), "--subprocesses", "--threads",
             "--idle", "--nonblocking", "--rate", str(args.rate),
             "--duration", str(int(args.seconds)), "--format", "raw",
             "--output", str(out / "stacks.txt")],
            stdout=log, stderr=subprocess.STDOUT,
        )  # fmt: skip
    try:
        t0 = time.perf_counter()
        cpu_start = {name: thread_seconds(pid) for name, pid in pids.items()}
        rates["with"] = env_steps_per_s(base, args.seconds)
        if spy.wait(60) != 0:
            sys.exit(f"py-spy failed; see {out / 'py-spy.log'}")
        wall = time.perf_counter() - t0
        cpu_end = {name: thread_seconds(pid) for name, pid in pids.items()}
    finally:
        if spy.poll() is None:
            spy.kill()
    rates["without"].append(env_steps_per_s(base, args.seconds))
    return {"pids": pids, "rates": rates, "wall": wall, "cpu_start": cpu_start,
            "cpu_end": cpu_end}  # fmt: skip


def shares_of(samples: dict[tuple[int, int], Counter], run: dict) -> dict:
    """Per process: its main thread's samples per bucket, and the cores (CPU seconds over
    wall seconds) of its main thread, its other Python threads and its native threads."""
    shares = {}
    wall = run["wall"]
    for name, pid in run["pids"].items():
        python_threads = {tid: c for (p, tid), c in samples.items() if p == pid}
        start, end = run["cpu_start"][name], run["cpu_end"][name]
        spent = {t: end[t] - start.get(t, 0.0) for t in end}
        main_s = spent.get(pid, 0.0)
        python_s = sum(s for t, s in spent.items() if t in python_threads and t != pid)
        all_s = sum(spent.values())
        shares[name] = {
            "pid": pid,
            "buckets": dict(python_threads.get(pid, Counter())),
            "cores": {"all": all_s / wall, "main": main_s / wall, "python": python_s / wall,
                      "native": (all_s - main_s - python_s) / wall},
        }  # fmt: skip
    return shares


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, default=ROOT / "configs" / "compact_cpu.yaml")
    parser.add_argument("--actors", type=int, default=2)
    parser.add_argument("--warmup", type=float, default=60.0, help="s before sampling")
    parser.add_argument("--seconds", type=float, default=120.0, help="s of each window")
    parser.add_argument("--rate", type=int, default=50, help="py-spy samples per second")
    parser.add_argument("--out", type=Path, default=ROOT / "runs" / "time-shares")
    parser.add_argument("--set", action="append", default=[], metavar="PATH=VALUE")
    args = parser.parse_args()
    if sys.version_info < (3, 11):  # py-spy names functions Class.method from 3.11 on
        sys.exit("bench_time_shares needs Python 3.11 or newer (the lock's Python)")
    out = args.out.resolve()
    if (out / "run").exists():
        sys.exit(f"{out / 'run'} exists: pick another --out")
    out.mkdir(parents=True, exist_ok=True)
    data = yaml.safe_load(args.config.read_text()) or {}
    data.setdefault("trainer", {})["iterations"] = 10**8
    apply_settings(data, args.set)
    config = out / "config.yaml"
    config.write_text(yaml.safe_dump(data))
    base = free_port()
    cmd = [sys.executable, "-m", "services.cluster", "--config", str(config), "--actors",
           str(args.actors), "--run-dir", str(out / "run"), "--port", str(free_port()),
           "--metrics-base", str(base), "--evaluation-episodes", "0"]  # fmt: skip
    load = os.getloadavg()[0]
    with (out / "cluster.log").open("wb") as log:
        cluster = subprocess.Popen(cmd, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)
    try:
        time.sleep(args.warmup)
        if cluster.poll() is not None:
            sys.exit(f"the cluster exited; see {out / 'cluster.log'}")
        run = sample(cluster, base, args, out)
    finally:
        cluster.send_signal(signal.SIGINT)
        cluster.wait(120)
    samples = parse_raw((out / "stacks.txt").read_text())
    if not any((pid, pid) in samples for pid in run["pids"].values()):
        sys.exit(f"no main-thread samples parsed from {out / 'stacks.txt'}")
    shares = shares_of(samples, run)
    rates = run["rates"]
    ratio = rates["with"] / statistics.fmean(rates["without"])
    result = {"config": str(args.config), "set": args.set, "actors": args.actors,
              "load_before": load, "env_steps_per_s": {**rates, "with / without": ratio},
              "seconds": run["wall"], "rate": args.rate, "shares": shares}  # fmt: skip
    (out / "shares.json").write_text(json.dumps(result, indent=1))
    print(
        f"{args.config.name} {' '.join(args.set)}, {args.actors} actors, load average "
        f"before {load:.2f}; env-steps/s without py-spy {rates['without'][0]:.0f} and "
        f"{rates['without'][1]:.0f}, with it {rates['with']:.0f} ({ratio:.2f})"
    )
    print(table(shares, run["wall"]))


if __name__ == "__main__":
    main()
