"""The learner's update in a plain process against the same update inside a running learner
service, on the same batches, taking turns.

    python benchmarks/bench_learner_service.py [--config configs/default.yaml] [--threads 2]
        [--rounds 4] [--updates 3] [--data random|env]

Every side runs ``CTSPPO.update`` at ``--config``'s sizes on the same batches (the seed's
initial weights; the learner's batch shape: ``cluster.learner_batch_env_steps`` over
``trainer.steps_per_env``), each in a fresh process with ``--threads`` torch threads. The
batches are ``bench_learner``'s valid random ones (``--data random``) or rollouts of the
simulator (``--data env``: the actor's collector on the config's envs, collected untimed
before the updates, with the side's own policy):
  (a) plain: a process that builds the update and nothing else (the in-process trainer's
      update without its envs);
  (b) service: a ``LearnerService`` started against a real router (mutual TLS, the
      learner's own identity): its Zenoh session, subscribers, queryables, liveliness
      token, Prometheus endpoint and TensorBoard writer are up, and its update is called
      directly, so no chunk is decoded and no weights are published in between;
  (c) chunks: as (b), but every batch first goes the way an actor's rollout does: encoded
      as one rollout chunk (``RolloutHeader`` + arrays), then ``decode_chunk``,
      ``chunk_batch`` and ``concat_envs`` as the service's ``next_batch`` does (untimed),
      so the update sees the batch's memory layout after the wire.
Each process runs one untimed warm-up update, then ``--updates`` timed ones; the sides
rotate (abc, cba, ...) for ``--rounds`` rounds, 2 s apart. It prints each side's median
update seconds and the per-round ratios (b) / (a) and (c) / (a). Ratios near 1 put a
cluster's slower update outside what the learner process does around its update; above
1, inside it.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

SIDES = ("plain", "service", "chunks")


def batches(algo, cfg, count: int, data: str) -> list:
    """``count`` batches of the learner's batch shape: valid random ones from seed 0, or
    with ``data == "env"`` rollouts of the simulator under ``algo``'s policy."""
    import torch
    from bench_learner import _make_batch

    t = cfg.trainer.steps_per_env
    n = max(cfg.cluster.learner_batch_env_steps // t, 1)
    if data == "env":
        from cts.runners.collector import RolloutCollector
        from sim.env import Go1VecEnv

        env = Go1VecEnv(cfg.env, seed=cfg.seed, num_envs=n)
        collector = RolloutCollector(env, algo.policy, t, cfg.trainer.device)
        return [collector.collect()[0] for _ in range(count)]
    gen = torch.Generator().manual_seed(0)
    return [_make_batch(algo, cfg, t, n, gen) for _ in range(count)]


def through_chunk(batch, cfg):
    """``batch`` after the wire: one encoded rollout chunk, decoded and checked as the
    learner service does."""
    from common.channels import ROLLOUT
    from common.messages import RolloutHeader
    from common.wire import encode
    from cts.storage.rollout import concat_envs
    from services.learner.service import chunk_batch, decode_chunk

    header = RolloutHeader(
        actor="bench", session="0" * 16, chunk=0, policy_version=0,
        num_steps=batch.num_steps, num_envs=batch.num_envs,
        num_students=int(batch.student_ids.numel()), seconds=0.0,
    )  # fmt: skip
    arrays = {f: getattr(batch, f).numpy() for f in batch.__dataclass_fields__}
    payload = encode(ROLLOUT, header, arrays)
    return concat_envs([chunk_batch(decode_chunk(payload, cfg), cfg)])


def timed_updates(algo, cfg, updates: int, data: str, wire: bool = False) -> list[float]:
    """Seconds of each of ``updates`` updates after one warm-up, on fresh batches (each
    through a rollout chunk first with ``wire``)."""
    work = batches(algo, cfg, updates + 1, data)
    if wire:
        work = [through_chunk(b, cfg) for b in work]
    algo.update(work[0])
    seconds = []
    for b in work[1:]:
        t0 = time.perf_counter()
        algo.update(b)
        seconds.append(time.perf_counter() - t0)
    return seconds


def child(args: argparse.Namespace) -> None:
    """One side in this process; prints its update seconds as JSON."""
    import torch

    from cts.config import load_config

    cfg = load_config(args.config)
    torch.set_num_threads(args.threads)
    if args.side == "plain":
        from cts.algorithms.cts_ppo import CTSPPO

        torch.manual_seed(cfg.seed)
        seconds = timed_updates(CTSPPO(cfg, cfg.trainer.device), cfg, args.updates, args.data)
    else:
        from common.credentials import Credentials
        from services.learner.service import LearnerService

        creds = Credentials.load(Path(args.credentials), "learner")
        with tempfile.TemporaryDirectory() as run_dir:
            svc = LearnerService(cfg, Path(run_dir), args.router, metrics_port=args.port,
                                 threads=args.threads, credentials=creds)  # fmt: skip
            svc.start()
            try:
                seconds = timed_updates(svc.alg, cfg, args.updates, args.data,
                                        args.side == "chunks")  # fmt: skip
            finally:
                svc.close()
    print(json.dumps({"side": args.side, "seconds": seconds}))


def run_side(args: argparse.Namespace, side: str, router: str, creds: Path) -> list[float]:
    from bench_cluster import free_port

    cmd = [sys.executable, __file__, "--child", side, "--config", str(args.config),
           "--threads", str(args.threads), "--updates", str(args.updates), "--router", router,
           "--credentials", str(creds), "--port", str(free_port()), "--data", args.data,
           ]  # fmt: skip
    env = dict(os.environ, OMP_NUM_THREADS=str(args.threads))
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=ROOT)
    if out.returncode != 0:
        sys.exit(f"the {side} side failed ({out.returncode}):\n{out.stderr[-4000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])["seconds"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--config", type=Path, default=ROOT / "configs/default.yaml")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=4)
    parser.add_argument("--updates", type=int, default=3, help="timed, per process")
    parser.add_argument("--data", choices=("random", "env"), default="random")
    parser.add_argument("--child", choices=SIDES, dest="side", help=argparse.SUPPRESS)
    parser.add_argument("--router", help=argparse.SUPPRESS)
    parser.add_argument("--credentials", help=argparse.SUPPRESS)
    parser.add_argument("--port", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.side:
        child(args)
        return
    from bench_cluster import free_port

    from common.credentials import make_credentials

    with tempfile.TemporaryDirectory() as tmp:
        creds = make_credentials(Path(tmp) / "credentials")
        router = f"tls/127.0.0.1:{free_port()}"
        log = open(Path(tmp) / "router.log", "wb")
        proc = subprocess.Popen(
            [sys.executable, "-m", "services.router", "--listen", router,
             "--credentials", str(creds)],
            stdout=log, stderr=subprocess.STDOUT, cwd=ROOT,
        )  # fmt: skip
        try:
            time.sleep(2.0)
            medians: dict[str, list[float]] = {s: [] for s in SIDES}
            ratios: dict[str, list[float]] = {s: [] for s in SIDES[1:]}
            for r in range(args.rounds):
                order = SIDES if r % 2 == 0 else SIDES[::-1]
                got = {}
                for side in order:
                    time.sleep(2.0)  # the last process's exit out of the way
                    got[side] = run_side(args, side, router, creds)
                for side in SIDES:
                    medians[side].append(statistics.median(got[side]))
                for side in SIDES[1:]:
                    ratios[side].append(medians[side][-1] / medians["plain"][-1])
                print(f"round {r + 1} ({', '.join(order)}): " + ", ".join(
                    f"{s} {medians[s][-1]:.3f} s" for s in SIDES) + "; " + ", ".join(
                    f"{s} / plain {ratios[s][-1]:.3f}" for s in SIDES[1:]), flush=True)  # fmt: skip
        finally:
            proc.terminate()
            proc.wait(30)
    print(f"config {args.config.name}, {args.data} batches, {args.threads} threads, "
          f"{args.rounds} rounds x {args.updates} updates per side")  # fmt: skip
    for side in SIDES:
        v = medians[side]
        print(f"  {side:<8} update s: median {statistics.median(v):.3f} "
              f"(min {min(v):.3f}, max {max(v):.3f})")  # fmt: skip
    for side in SIDES[1:]:
        v = ratios[side]
        print(f"  {side} / plain per round: {', '.join(f'{x:.3f}' for x in v)}; "
              f"median {statistics.median(v):.3f}")  # fmt: skip


if __name__ == "__main__":
    main()
