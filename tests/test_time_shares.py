"""The time-share benchmark's stack buckets: they name functions that exist, and they sort
real py-spy samples of a stepping env into physics and the env's own code."""

from __future__ import annotations

import importlib
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_time_shares import BUCKETS, ORDER, bucket, parse_raw, py_spy, role  # noqa: E402


@pytest.mark.parametrize(("module", "name"), sorted({(m, n) for m, n, _, _ in BUCKETS}))
def test_every_bucket_names_a_function_that_exists(module: str, name: str) -> None:
    obj = importlib.import_module(module)
    for part in name.split("."):
        obj = getattr(obj, part)  # a renamed function fails here, not silently in the table
    assert callable(obj)


def test_every_bucket_is_in_the_table() -> None:
    assert {b for _, _, b, _ in BUCKETS} <= set(ORDER)


def frames(*funcs: str) -> list[str]:
    return [f"{f} (somewhere.py:1)" for f in funcs]


def test_the_deepest_bucket_wins_and_a_final_one_ends_the_search() -> None:
    step = ("ActorService.serve", "RolloutCollector.collect", "Go1VecEnv.step")
    assert bucket(frames(*step, "Go1VecEnv._simulate")) == "physics"
    assert bucket(frames(*step, "Go1VecEnv._update_depth", "DepthCamera.render")) == (
        "depth rendering"
    )
    assert bucket(frames(*step, "reward_terms")) == "observation and reward"
    assert bucket(frames("ActorService.serve", "RolloutCollector.collect")) == "rollout assembly"
    # the update runs the policy's modules too, and stays the update
    assert bucket(frames("LearnerService.step", "CTSPPO.update", "CTSPolicy.act")) == "update"


def test_an_actor_waiting_for_weights_that_arrive_takes_them_in() -> None:
    wait = ("ActorService.serve", "ActorService.run_one_chunk", "ActorService._wait_for_weights")
    assert bucket(frames(*wait, "Event.wait", "Condition.wait")) == "waiting for weights or slots"
    assert bucket(frames(*wait, "ActorService._swap_weights", "Module.load_state_dict")) == (
        "taking in weights"
    )


def test_raw_lines_parse_per_process_and_thread_named_or_not() -> None:
    text = "\n".join([
        'process 10:"python -m services.cluster";process 11:"python -m services.learner";'
        "thread (11): MainThread;LearnerService.serve (s.py:1);CTSPPO.update (c.py:2) 7",
        'process 10:"python -m services.cluster";process 11:"python -m services.learner";'
        "thread (11): MainThread;LearnerService.serve (s.py:1);CTSPPO.update (c.py:3) 2",
        'process 10:"python -m services.cluster";process 11:"python -m services.learner";'
        "thread (15);LearnerService._on_rollout (s.py:9) 4",
        "not a sample line",
    ])  # fmt: skip
    samples = parse_raw(text)
    assert samples[(11, 11)] == {"update": 9}
    assert samples[(11, 15)] == {"other": 4}  # a Zenoh thread running a Python callback
    assert set(samples) == {(11, 11), (11, 15)}


def test_blocked_stacks_are_waiting_or_idle() -> None:
    batch = ("LearnerService.serve", "LearnerService.step", "LearnerService.next_batch")
    assert bucket(frames(*batch, "Queue.get", "Condition.wait")) == "waiting for a batch"
    assert bucket(frames(*batch, "chunk_batch")) == "batch assembly"
    assert bucket(frames("Service.run_forever", "Event.wait", "Condition.wait")) == "idle"
    assert bucket([]) == "idle"
    assert bucket(frames("Service.run_forever", "something_busy")) == "other"


def test_roles_come_from_command_lines() -> None:
    assert role("/v/bin/python -m services.actor --threads 1 --run r --id actor-1 --x") == (
        "actor-1"
    )
    assert role("/v/bin/python -m services.learner --config c.yaml") == "learner"
    assert role("/v/bin/python -m services.cluster --actors 2") == "launcher"


def test_real_samples_of_a_stepping_env_are_mostly_physics(tmp_path: Path) -> None:
    """py-spy (the dev extra) samples a process that steps a small env; its raw output parses
    into per-thread buckets, and the env's stepping shows up as physics and env code."""
    script = tmp_path / "step.py"
    script.write_text(
        textwrap.dedent(f"""
        import sys, time
        sys.path.insert(0, {str(ROOT)!r})
        import numpy as np
        from cts.config import make_config
        from sim.env import Go1VecEnv
        cfg = make_config()
        env = Go1VecEnv(cfg.env.model_copy(update={{"num_envs": 8}}), seed=0)
        env.reset()
        print("ready", flush=True)
        end = time.monotonic() + 6
        while time.monotonic() < end:
            env.step(np.zeros((8, 12), np.float32))
    """)
    )
    proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
        out = tmp_path / "stacks.txt"
        spy = subprocess.run(
            [py_spy(), "record", "--pid", str(proc.pid),
             "--subprocesses", "--threads", "--idle", "--nonblocking", "--rate", "50",
             "--duration", "2", "--format", "raw", "--output", str(out)],
            capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        assert spy.returncode == 0, spy.stderr
    finally:
        proc.kill()
        proc.wait()
    samples = parse_raw(out.read_text())
    main = samples[(proc.pid, proc.pid)]
    total = sum(main.values())
    assert total >= 50  # 2 s at 50 Hz, less what a busy machine misses
    assert main["physics"] + main["observation and reward"] >= 0.8 * total
    assert main["physics"] > 0
