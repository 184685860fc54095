"""The walk command: a GIF of a checkpoint's policy on one tile, or a top-down path plot."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import yaml
from batches import small_config
from PIL import Image

from cts.algorithms.cts_ppo import CTSPPO
from cts.storage.checkpoint import learner_state, save_checkpoint
from evaluation.video import main

ROOT = Path(__file__).resolve().parents[1]


def _setup(tmp_path: Path) -> tuple[Path, Path]:
    cfg = small_config()
    ckpt = save_checkpoint(tmp_path / "ckpt", 0, learner_state(cfg, 0, CTSPPO(cfg, "cpu")), 2)
    config = tmp_path / "small.yaml"
    config.write_text(yaml.safe_dump(cfg.model_dump(mode="json")))
    return ckpt, config


def test_the_walk_is_written_as_a_gif_of_rendered_frames(tmp_path: Path) -> None:
    # in a process of its own, as a user runs it: MuJoCo picks its GL backend when it is
    # first imported, which in this test process happened long before
    ckpt, config = _setup(tmp_path)
    out = tmp_path / "walk.gif"
    args = [
        "--checkpoint",
        str(ckpt),
        "--config",
        str(config),
        "--terrain",
        "ascend",
        "--level",
        "1",
        "--seconds",
        "0.3",
        "--size",
        "96",
        "64",
        "--out",
        str(out),
    ]
    env = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"}
    done = subprocess.run([sys.executable, "-m", "evaluation.video", *args], env=env,
                          cwd=ROOT, capture_output=True, text=True, timeout=180)  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    with Image.open(out) as gif:
        assert gif.format == "GIF" and gif.size == (96, 64)
        assert gif.n_frames >= 2
        gif.seek(1)
        colours = gif.convert("RGB").getcolors(maxcolors=1 << 16)
        assert colours is None or len(colours) > 10  # a scene, not a blank frame
    assert "frames" in done.stdout and "not available" not in done.stderr


def test_the_path_plot_shows_the_tile(tmp_path: Path) -> None:
    ckpt, config = _setup(tmp_path)
    out = tmp_path / "walk.gif"
    args = ["--checkpoint", str(ckpt), "--config", str(config), "--terrain", "gap",
            "--seconds", "0.3", "--plot", "--out", str(out)]  # fmt: skip
    assert main(args) == 0
    with Image.open(out.with_suffix(".png")) as png:
        assert png.format == "PNG" and png.size[0] > 300
    assert not out.exists()


def test_a_missing_checkpoint_is_refused_clearly(tmp_path: Path, capsys) -> None:
    assert main(["--checkpoint", str(tmp_path / "none.pt")]) == 2
    assert "none.pt" in capsys.readouterr().err
