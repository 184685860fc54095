"""Checkpoints: written atomically (temp file, then rename), the last K kept, loaded without
executing code (``torch.load(weights_only=True)`` accepts tensors and plain containers only).

A checkpoint is a dict: ``iteration`` (int), ``config`` (the run's config as plain data),
``algorithm`` (``CTSPPO.state_dict()``: weights, optimisers, POPArt statistics, observation
normalisers, learning rate) and ``rng`` (torch's RNG state).
"""

from __future__ import annotations

import logging
import os
import re
from pathlib import Path
from typing import Any

import torch
from pydantic import ValidationError

from common.config import RunConfig

log = logging.getLogger(__name__)
PATTERN = re.compile(r"^model_(\d+)\.pt$")


class CheckpointError(ValueError):
    """A checkpoint file is missing, unreadable or not one of ours."""


class IncompatibleCheckpointError(ValueError):
    """A checkpoint was written for networks or observations of another shape."""


def checkpoint_path(folder: Path, iteration: int) -> Path:
    return folder / f"model_{iteration:06d}.pt"


def save_checkpoint(folder: Path, iteration: int, state: dict[str, Any], keep: int) -> Path:
    """Write ``state`` as the checkpoint of ``iteration`` and delete all but the newest
    ``keep`` checkpoints in ``folder``; returns the file written."""
    folder.mkdir(parents=True, exist_ok=True)
    path = checkpoint_path(folder, iteration)
    tmp = path.with_suffix(".pt.tmp")
    with open(tmp, "wb") as f:
        torch.save(state, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    for old in list_checkpoints(folder)[:-keep]:
        old.unlink(missing_ok=True)
    return path


def list_checkpoints(folder: Path) -> list[Path]:
    """Checkpoint files in ``folder``, oldest first."""
    if not folder.is_dir():
        return []
    found = [(int(m.group(1)), p) for p in folder.iterdir() if (m := PATTERN.match(p.name))]
    return [p for _, p in sorted(found)]


def load_checkpoint(path: Path, device: torch.device | str = "cpu") -> dict[str, Any]:
    """Read a checkpoint safely; raises ``CheckpointError`` naming the file and problem."""
    try:
        state = torch.load(path, map_location=device, weights_only=True)
    except FileNotFoundError:
        raise CheckpointError(f"{path}: no such checkpoint") from None
    except Exception as err:  # unpickling refused, truncated file, not a torch file
        raise CheckpointError(f"{path}: cannot be read safely: {err}") from None
    if not isinstance(state, dict):
        raise CheckpointError(f"{path}: not a training checkpoint (a {type(state).__name__})")
    missing = {"iteration", "config", "algorithm", "rng"} - set(state)
    if missing:
        raise CheckpointError(f"{path}: not a training checkpoint (missing {sorted(missing)})")
    return state


def check_compatible(cfg: RunConfig, saved: dict) -> None:
    """Raise ``IncompatibleCheckpointError`` naming every network or observation setting that
    differs between ``cfg`` and a checkpoint's saved config, or the saved config's errors
    if it is not a valid config of this version (refused, as an incompatible one is)."""
    try:
        old = RunConfig.model_validate(saved)
    except ValidationError as err:
        raise IncompatibleCheckpointError(
            f"the checkpoint's config is not a valid config here: {err}"
        ) from None
    diffs = [
        f"policy.{k}: checkpoint {v!r}, config {getattr(cfg.policy, k)!r}"
        for k, v in old.policy.model_dump().items()
        if getattr(cfg.policy, k) != v and k not in ("init_std",)
    ]
    ob_old, ob_new = old.env.observations, cfg.env.observations
    if ob_old.history_length != ob_new.history_length:
        diffs.append(
            f"env.observations.history_length: checkpoint {ob_old.history_length}, "
            f"config {ob_new.history_length}"
        )
    old_hw, new_hw = (
        (ob_old.depth.height, ob_old.depth.width),
        (ob_new.depth.height, ob_new.depth.width),
    )
    if old_hw != new_hw:
        diffs.append(
            f"env.observations.depth (height, width): checkpoint {old_hw}, config {new_hw}"
        )
    if diffs:
        raise IncompatibleCheckpointError(
            "checkpoint does not fit this config:\n  " + "\n  ".join(diffs)
        )


def learner_state(cfg: RunConfig, iteration: int, alg) -> dict[str, Any]:
    """The checkpoint of a learner (``CTSPPO``) at ``iteration``."""
    return {
        "iteration": iteration,
        "config": cfg.model_dump(mode="json"),
        "algorithm": alg.state_dict(),
        "rng": {
            "torch": torch.get_rng_state(),
            "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
        },
    }


def restore_learner(alg, cfg: RunConfig, path: Path) -> int:
    """Load a checkpoint into ``alg`` (refusing one of other network shapes) and torch's RNG;
    returns its iteration."""
    state = load_checkpoint(path, alg.device)
    check_compatible(cfg, state["config"])
    alg.load_state_dict(state["algorithm"])
    torch.set_rng_state(state["rng"]["torch"].cpu())
    if state["rng"].get("cuda") and torch.cuda.is_available():
        torch.cuda.set_rng_state_all([r.cpu() for r in state["rng"]["cuda"]])
    return int(state["iteration"])


def restore_newest(alg, cfg: RunConfig, folder: Path) -> tuple[int, Path] | None:
    """Restore the newest readable checkpoint in ``folder`` (an unreadable one is skipped
    with a warning, an incompatible one refused); (iteration, path), or None if none."""
    for path in reversed(list_checkpoints(folder)):
        try:
            return restore_learner(alg, cfg, path), path
        except CheckpointError as err:
            log.warning("skipping checkpoint: %s", err)
    return None
