"""What mutual TLS and access control cost: the same measurements with them on and off.

    python benchmarks/bench_security.py [--config configs/compact_cpu.yaml] [--rounds 2]

(a) Transport, raw Zenoh: a router and two clients in this process, messages of a rollout
    chunk's and a weights message's size (encoded from the config): the latency from put
    to the subscriber's callback (median and 90th percentile of 200, one at a time), and
    the throughput of 200 chunks sent back to back. Zenoh's shared memory is off here, as
    it is between machines: on one host Zenoh hands large messages over in shared memory
    and TLS never sees them.
(b) The cluster (``bench_cluster.run_cluster``: router, learner, curriculum service and one
    actor as processes, overlapped, one chunk a batch): env-steps/s into the learner's
    updates over ``--iterations`` iterations, and the actor's weights delay (learner
    publishing -> first use).
Each round runs TLS and plain TCP back to back, taking turns (TLS first in odd rounds,
TCP first in even ones), so slow drift of the machine falls on both sides; ratios are
TLS / TCP.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

import yaml

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_cluster import free_port, run_cluster


def sample_messages(cfg) -> dict[str, bytes]:
    """A real rollout chunk and weights message of ``cfg``'s sizes."""
    import torch

    from common.channels import ROLLOUT
    from common.messages import RolloutHeader
    from common.wire import encode
    from cts.modules.cts_policy import CTSPolicy
    from cts.storage.rollout import rollout_dims, rollout_specs
    from services.learner.service import weights_message

    t, n = cfg.trainer.steps_per_env, cfg.env.num_envs
    s = round(n * cfg.student_fraction)
    dims = rollout_dims(t, n, s)
    arrays = {}
    for name, spec in rollout_specs(cfg).items():
        shape = spec.resolve(dims)
        arrays[name] = torch.zeros(shape, dtype=getattr(torch, spec.dtype)).numpy()
    header = RolloutHeader(
        actor="bench", session="0" * 16, chunk=0, policy_version=0, num_steps=t, num_envs=n,
        num_students=s, seconds=1.0,
    )  # fmt: skip
    policy = CTSPolicy(cfg.policy, cfg.env)
    return {
        "rollout chunk": encode(ROLLOUT, header, arrays),
        "weights": weights_message(policy, "0" * 16, 0),
    }


def transport(secure: bool, messages: dict[str, bytes], creds_dir: Path) -> dict:
    """Latency and throughput between two clients through one router, no shared memory."""
    import zenoh

    from common.credentials import Credentials, read_access
    from common.transport import RELIABLE, client_config, router_config
    from services.router.access_control import access_control

    endpoint = f"{'tls' if secure else 'tcp'}/127.0.0.1:{free_port()}"

    def creds(role: str) -> Credentials | None:  # the actor's: the identity of id "bench"
        folder = creds_dir / "actors" / "bench" if role == "actor" else creds_dir
        return Credentials.load(folder, role) if secure else None

    def no_shm(config: zenoh.Config) -> zenoh.Config:
        config.insert_json5("transport/shared_memory/enabled", "false")
        return config

    acl = access_control(read_access(creds_dir)) if secure else None
    router = zenoh.open(no_shm(router_config(endpoint, creds("router"), acl, 2**27)))
    time.sleep(0.3)
    sender = zenoh.open(no_shm(client_config(endpoint, creds("actor"), 2**27)))
    receiver = zenoh.open(no_shm(client_config(endpoint, creds("learner"), 2**27)))
    got = threading.Semaphore(0)
    arrived: list[float] = []

    def on_sample(_sample) -> None:
        arrived.append(time.perf_counter())
        got.release()

    key = "cts/bench/rollout/bench"
    sub = receiver.declare_subscriber(key, on_sample)
    pub = sender.declare_publisher(key, **RELIABLE)
    time.sleep(0.5)
    out = {}
    try:
        for name, payload in messages.items():
            lat = []
            for _ in range(200):
                t0 = time.perf_counter()
                pub.put(payload)
                got.acquire(timeout=10)
                lat.append(arrived[-1] - t0)
            t0 = time.perf_counter()
            for _ in range(200):
                pub.put(payload)
            for _ in range(200):
                got.acquire(timeout=30)
            wall = arrived[-1] - t0
            q = statistics.quantiles(lat, n=10)
            out[name] = {
                "median_ms": statistics.median(lat) * 1e3,
                "p90_ms": q[-1] * 1e3,
                "mb_per_s": 200 * len(payload) / wall / 1e6,
                "bytes": len(payload),
            }
    finally:
        sub.undeclare()
        pub.undeclare()
        sender.close()
        receiver.close()
        router.close()
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, default=Path("configs/compact_cpu.yaml"))
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--iterations", type=int, default=20)
    args = parser.parse_args()
    from common.credentials import make_credentials
    from cts.config import load_config
    from services.cluster.cores import core_plan

    cfg = load_config(args.config)
    messages = sample_messages(cfg)
    chunk = cfg.env.num_envs * cfg.trainer.steps_per_env
    data = yaml.safe_load(args.config.read_text()) or {}
    data.setdefault("cluster", {}).update(learner_batch_env_steps=chunk, max_policy_lag=4)
    plan = core_plan(sorted(os.sched_getaffinity(0)), 1, handoff=False)
    results: dict[bool, dict[str, list]] = {True: {}, False: {}}
    with tempfile.TemporaryDirectory() as tmp:
        creds_dir = make_credentials(Path(tmp) / "credentials", actors=["bench"])
        bench_cfg = Path(tmp) / "bench.yaml"
        bench_cfg.write_text(yaml.safe_dump(data))
        for r in range(args.rounds):
            for secure in (True, False) if r % 2 == 0 else (False, True):
                res = results[secure]
                for name, m in transport(secure, messages, creds_dir).items():
                    res.setdefault(name, []).append(m)
                c = run_cluster(bench_cfg, args.iterations, plan, secure=secure)
                res.setdefault("cluster", []).append(c)
                print(f"round {r + 1} {'TLS' if secure else 'TCP'}: {c['rate']:,.0f} env-steps/s",
                      flush=True)  # fmt: skip
    print(
        f"\n{args.config}: {cfg.env.num_envs} envs x {cfg.trainer.steps_per_env} steps, "
        f"{args.rounds} rounds, {os.cpu_count()} cores; figures are medians over rounds"
    )
    med = statistics.median
    print(f"{'(a) transport':<34}{'TLS + ACL':>14}{'plain TCP':>14}{'TLS / TCP':>11}")
    for name in messages:
        tls, tcp = results[True][name], results[False][name]
        size = tls[0]["bytes"]
        for field, unit in (("median_ms", "ms"), ("p90_ms", "ms"), ("mb_per_s", "MB/s")):
            a, b = med(x[field] for x in tls), med(x[field] for x in tcp)
            label = f"{name} ({size / 1e3:,.0f} kB) {field.split('_')[0]}"
            print(f"{label:<34}{a:>11.2f} {unit:<2}{b:>11.2f} {unit:<2}{a / b:>11.3f}")
    tls, tcp = results[True]["cluster"], results[False]["cluster"]
    a, b = med(x["rate"] for x in tls), med(x["rate"] for x in tcp)
    print(f"{'(b) cluster env-steps/s':<34}{a:>14,.0f}{b:>14,.0f}{a / b:>11.3f}")
    da = med(d for x in tls for d in x["weights_delay"]) * 1e3
    db = med(d for x in tcp for d in x["weights_delay"]) * 1e3
    print(f"{'(b) weights delay, median ms':<34}{da:>14.1f}{db:>14.1f}{da / db:>11.3f}")
    print("per round, env-steps/s: TLS " + ", ".join(f"{x['rate']:,.0f}" for x in tls)
          + "; TCP " + ", ".join(f"{x['rate']:,.0f}" for x in tcp))  # fmt: skip


if __name__ == "__main__":
    main()
