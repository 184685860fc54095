"""The one-command local cluster (``python -m services.cluster``) as a user runs it: a run
that completes says so and ends with the evaluation of its last checkpoint (tables and a
GIF), a complete run started again says so at once, a run given more iterations goes on
from its checkpoint, and the learner writes TensorBoard scalars."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from test_cluster import CONFIG, free_port

from cts.storage.checkpoint import list_checkpoints


def launch(cfg: Path, run_dir: Path, *extra: str) -> str:
    """Run the launcher until it stops by itself; its console output."""
    base = free_port()
    while not all(_free(base + i) for i in range(3)):
        base = free_port()
    cmd = [
        sys.executable, "-m", "services.cluster", "--config", str(cfg), "--actors", "1",
        "--run-dir", str(run_dir), "--port", str(free_port()), "--metrics-base", str(base),
        *extra,
    ]  # fmt: skip
    env = dict(os.environ, PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1")
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr
    return done.stdout


def _free(port: int) -> bool:
    import socket

    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def test_a_run_says_when_it_is_complete_and_goes_on_when_given_more(tmp_path: Path) -> None:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    cfg = tmp_path / "run.yaml"
    cfg.write_text(CONFIG.replace("save_interval: 2", "save_interval: 2\n  iterations: 3"))
    run_dir = tmp_path / "run"
    out = launch(cfg, run_dir, "--evaluation-episodes", "1")
    assert "is complete: the learner has done its 3 iterations" in out, out
    assert "--iterations 6" in out
    assert list_checkpoints(run_dir / "checkpoints")[-1].name == "model_000003.pt"
    # the end: the last checkpoint's tables printed, a GIF (or, without GL, its path plot)
    assert f"evaluating {run_dir / 'checkpoints' / 'model_000003.pt'}" in out, out
    header = next(line for line in out.splitlines() if line.startswith("| Method"))
    assert all(f"| 0-1 {t} |" in header for t in ("F", "A", "D", "G", "CU", "CD")), header
    assert "success" in out.lower()
    eval_dir = run_dir / "eval"
    assert (eval_dir / "table2_tracking_error.md").is_file()
    assert (eval_dir / "walk_flat.gif").is_file() or (eval_dir / "walk_flat.png").is_file()
    assert f"evaluation tables and figures in {eval_dir}" in out

    events = EventAccumulator(str(run_dir / "tensorboard"))
    events.Reload()
    tags = events.Tags()["scalars"]
    assert {"loss/value_loss", "samples_per_second", "curriculum_level_mean/flat"} <= set(tags)
    assert [e.step for e in events.Scalars("loss/value_loss")] == [1, 2, 3]

    # complete: the learner resumes at 3 and stops at once
    again = launch(cfg, run_dir, "--evaluation-episodes", "0")
    assert "is complete: the learner has done its 3 iterations" in again, again
    assert list_checkpoints(run_dir / "checkpoints")[-1].name == "model_000003.pt"

    more = launch(cfg, run_dir, "--iterations", "5", "--evaluation-episodes", "0")
    assert "is complete: the learner has done its 5 iterations" in more, more
    assert list_checkpoints(run_dir / "checkpoints")[-1].name == "model_000005.pt"
