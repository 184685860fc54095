"""Checkpoints: written atomically and durably (``common.atomic_file``), the last K kept,
loaded without executing code (``torch.load(weights_only=True)`` accepts tensors and plain
containers only). A state with a NaN or infinite tensor is neither written nor loaded: a
diverged run must not replace, or be resumed from, a good checkpoint.

A checkpoint is a dict: ``iteration`` (int), ``config`` (the run's config as plain data),
``algorithm`` (``CTSPPO.state_dict()``: weights, optimisers, POPArt statistics, observation
normalisers, learning rate) and ``rng`` (torch's RNG state).
"""

from __future__ import annotations

import logging
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import torch
from pydantic import ValidationError

from common.atomic_file import fsync_dir, write_atomic
from cts.config import RunConfig

log = logging.getLogger(__name__)
PATTERN = re.compile(r"^model_(\d+)\.pt$")


class CheckpointError(ValueError):
    """A checkpoint file is missing, unreadable or not one of ours."""


class NonFiniteCheckpointError(CheckpointError):
    """A checkpoint holds NaN or infinite values."""


class IncompatibleCheckpointError(ValueError):
    """A checkpoint was written for networks or observations of another shape."""


class NonFiniteStateError(ValueError):
    """A state to be saved holds NaN or infinite values; nothing was written."""


def non_finite_keys(state: Any, prefix: str = "") -> list[str]:
    """Dotted paths of the floating-point tensors in ``state`` (nested dicts, lists and
    tuples) that hold a NaN or an infinity."""
    return [key for key, t in _tensors(state, prefix) if not _all_finite(t)]


def _tensors(node: Any, prefix: str) -> Iterator[tuple[str, torch.Tensor]]:
    if isinstance(node, torch.Tensor):
        yield prefix, node
        return
    if isinstance(node, dict):
        items: Any = node.items()
    elif isinstance(node, (list, tuple)):
        items = enumerate(node)
    else:
        return
    for k, v in items:
        yield from _tensors(v, f"{prefix}.{k}" if prefix else str(k))


def _all_finite(t: torch.Tensor) -> bool:
    if not (t.is_floating_point() or t.is_complex()):
        return True
    return bool(torch.isfinite(t).all())


def _key_list(keys: list[str], most: int = 8) -> str:
    more = f" and {len(keys) - most} more" if len(keys) > most else ""
    return ", ".join(keys[:most]) + more


def checkpoint_path(folder: Path, iteration: int) -> Path:
    return folder / f"model_{iteration:06d}.pt"


def save_checkpoint(folder: Path, iteration: int, state: dict[str, Any], keep: int) -> Path:
    """Write ``state`` as the checkpoint of ``iteration``, then delete all but the newest
    ``keep`` checkpoints in ``folder`` (never the one just written); returns the file written.

    Raises ``NonFiniteStateError`` (nothing written) if a tensor in ``state`` is not finite,
    ``WriteError`` (an ``OSError``; the older checkpoints untouched) if the write fails."""
    bad = non_finite_keys(state)
    if bad:
        raise NonFiniteStateError(
            f"checkpoint of iteration {iteration} not written: non-finite values in "
            + _key_list(bad)
        )
    path = checkpoint_path(folder, iteration)
    write_atomic(path, lambda f: torch.save(state, f))
    _prune(folder, keep, path)
    return path


def _prune(folder: Path, keep: int, written: Path) -> None:
    """Delete all but the newest ``keep`` checkpoints except ``written``; a failure to delete
    is logged (the new checkpoint is safe already)."""
    try:
        old = [p for p in list_checkpoints(folder)[:-keep] if p != written]
        for p in old:
            p.unlink(missing_ok=True)
        if old:
            fsync_dir(folder)
    except OSError as err:
        log.warning("cannot delete old checkpoints in %s: %s", folder, err)


def list_checkpoints(folder: Path) -> list[Path]:
    """Checkpoint files in ``folder``, oldest first."""
    if not folder.is_dir():
        return []
    found = [(int(m.group(1)), p) for p in folder.iterdir() if (m := PATTERN.match(p.name))]
    return [p for _, p in sorted(found)]


def load_checkpoint(path: Path, device: torch.device | str = "cpu") -> dict[str, Any]:
    """Read a checkpoint safely; raises ``CheckpointError`` naming the file and problem
    (``NonFiniteCheckpointError`` naming the keys of NaN or infinite tensors)."""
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
    bad = non_finite_keys(state)
    if bad:
        raise NonFiniteCheckpointError(f"{path}: non-finite values in {_key_list(bad)}")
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
    """Restore the newest readable checkpoint in ``folder`` (an unreadable one, or one with
    non-finite values, is skipped with a warning; an incompatible one refused);
    (iteration, path), or None if none."""
    for path in reversed(list_checkpoints(folder)):
        try:
            return restore_learner(alg, cfg, path), path
        except CheckpointError as err:
            log.warning("skipping checkpoint: %s", err)
    return None
