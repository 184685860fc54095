"""Durable writes: a full disk, a failed rename, a non-finite state or a corrupt file never
loses the last good checkpoint or curriculum state, and never leaves a temp file behind."""

from __future__ import annotations

import errno
import json
import os
import re
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch
from batches import small_config

import cts.curriculum_state as curriculum_state
from common.atomic_file import WriteError, fsync_dir, previous_path, write_atomic
from common.messages import TaskCounters
from common.tasks import NUM_LEVELS
from cts.algorithms.cts_ppo import CTSPPO
from cts.config import make_config
from cts.curriculum_state import CurriculumState, LeaseError
from cts.storage.checkpoint import (
    CheckpointError,
    NonFiniteCheckpointError,
    NonFiniteStateError,
    checkpoint_path,
    learner_state,
    list_checkpoints,
    load_checkpoint,
    non_finite_keys,
    restore_newest,
    save_checkpoint,
)

ENOSPC_TEXT = "[enforce fail at inline_container.cc:664] . PytorchStreamWriter failed writing "
ENOSPC_TEXT += "file data/0: file write failed: No space left on device"


def temp_files(folder: Path) -> list[str]:
    return [p.name for p in folder.iterdir() if p.name.endswith(".tmp")]


def tiny_checkpoint(iteration: int, value: float = 1.0, size: int = 4) -> dict:
    """The smallest dict ``load_checkpoint`` accepts."""
    return {
        "iteration": iteration,
        "config": {},
        "algorithm": {"w": torch.full((size,), value)},
        "rng": {"torch": torch.zeros(8, dtype=torch.uint8)},
    }


# ---------------------------------------------------------------------- write_atomic
def test_write_atomic_writes_replaces_and_leaves_no_temp(tmp_path: Path) -> None:
    path = tmp_path / "sub" / "f.bin"
    write_atomic(path, lambda f: f.write(b"one"))
    write_atomic(path, lambda f: f.write(b"two"))
    fsync_dir(path.parent)
    assert path.read_bytes() == b"two"
    assert sorted(p.name for p in path.parent.iterdir()) == ["f.bin"]


def test_fsync_dir_lets_be_a_filesystem_without_folder_sync(tmp_path: Path, monkeypatch) -> None:
    def fsync(code: int) -> None:
        raise OSError(code, os.strerror(code))

    monkeypatch.setattr(os, "fsync", lambda fd: fsync(errno.EINVAL))
    fsync_dir(tmp_path)
    monkeypatch.setattr(os, "fsync", lambda fd: fsync(errno.EIO))
    with pytest.raises(OSError, match="Input/output error"):
        fsync_dir(tmp_path)


@pytest.mark.parametrize(
    "cause",
    [OSError(errno.ENOSPC, "No space left on device"), RuntimeError(ENOSPC_TEXT)],
    ids=["oserror", "torch-runtimeerror"],
)
def test_a_full_disk_raises_write_error_and_keeps_the_old_file(
    tmp_path: Path, cause: Exception
) -> None:
    path = tmp_path / "f.bin"
    path.write_bytes(b"good")

    def fill_disk(f) -> None:
        f.write(b"partial")
        raise cause

    with pytest.raises(WriteError) as err:
        write_atomic(path, fill_disk)
    assert isinstance(err.value, OSError) and err.value.errno == errno.ENOSPC
    assert err.value.__cause__ is cause and err.value.path == path
    assert str(path) in str(err.value) and "No space left on device" in str(err.value)
    assert path.read_bytes() == b"good" and temp_files(tmp_path) == []


def test_any_writer_failure_is_a_write_error(tmp_path: Path) -> None:
    def broken(f) -> None:
        raise ValueError("cannot serialise")

    with pytest.raises(WriteError, match="ValueError: cannot serialise") as err:
        write_atomic(tmp_path / "f.bin", broken)
    assert err.value.errno is None
    assert list(tmp_path.iterdir()) == []


def test_keep_previous_rotates_only_after_a_complete_write(tmp_path: Path) -> None:
    path, prev = tmp_path / "s.json", tmp_path / "s.json.prev"
    write_atomic(path, lambda f: f.write(b"1"), keep_previous=prev)
    assert not prev.exists()
    write_atomic(path, lambda f: f.write(b"2"), keep_previous=prev)
    assert (path.read_bytes(), prev.read_bytes()) == (b"2", b"1")

    def fail(f) -> None:
        raise OSError(errno.ENOSPC, "No space left on device")

    with pytest.raises(WriteError):
        write_atomic(path, fail, keep_previous=prev)
    assert (path.read_bytes(), prev.read_bytes()) == (b"2", b"1")
    assert temp_files(tmp_path) == []


def test_a_failed_rename_puts_the_old_file_back(tmp_path: Path, monkeypatch) -> None:
    path, prev = tmp_path / "s.json", tmp_path / "s.json.prev"
    write_atomic(path, lambda f: f.write(b"1"), keep_previous=prev)
    real_replace = os.replace

    def replace(src, dst) -> None:
        if str(src).endswith(".tmp"):
            raise OSError(errno.EIO, "Input/output error")
        real_replace(src, dst)

    monkeypatch.setattr(os, "replace", replace)
    with pytest.raises(WriteError, match="Input/output error"):
        write_atomic(path, lambda f: f.write(b"2"), keep_previous=prev)
    assert path.read_bytes() == b"1" and temp_files(tmp_path) == []


# ---------------------------------------------------------------------- checkpoints
@pytest.mark.parametrize(
    "cause",
    [RuntimeError(ENOSPC_TEXT), OSError(errno.ENOSPC, "No space left on device")],
    ids=["torch-runtimeerror", "oserror"],
)
def test_a_full_disk_keeps_the_previous_checkpoint(
    tmp_path: Path, monkeypatch, cause: Exception
) -> None:
    folder = tmp_path / "ckpt"
    first = save_checkpoint(folder, 1, tiny_checkpoint(1), keep=1)
    real_save = torch.save

    def save_on_full_disk(obj, f, *args, **kwargs) -> None:
        f.write(b"PK\x03\x04 a partial zip")
        raise cause

    monkeypatch.setattr(torch, "save", save_on_full_disk)
    with pytest.raises(WriteError) as err:
        save_checkpoint(folder, 2, tiny_checkpoint(2), keep=1)
    monkeypatch.setattr(torch, "save", real_save)
    assert err.value.errno == errno.ENOSPC and "model_000002.pt" in str(err.value)
    assert list_checkpoints(folder) == [first] and temp_files(folder) == []
    assert load_checkpoint(first)["iteration"] == 1


def test_non_finite_state_is_not_written(tmp_path: Path) -> None:
    folder = tmp_path / "ckpt"
    first = save_checkpoint(folder, 1, tiny_checkpoint(1), keep=1)
    state = tiny_checkpoint(2)
    state["algorithm"]["optimizer"] = {
        "state": {0: {"step": torch.tensor(3.0), "exp_avg": torch.tensor([0.0, float("nan")])}},
        "param_groups": [{"lr": 1e-3, "params": [0]}],
    }
    state["algorithm"]["pair"] = (torch.ones(2), [torch.tensor([float("-inf")])])
    with pytest.raises(NonFiniteStateError) as err:
        save_checkpoint(folder, 2, state, keep=1)
    assert isinstance(err.value, ValueError)
    assert "algorithm.optimizer.state.0.exp_avg" in str(err.value)
    assert "algorithm.pair.1.0" in str(err.value)
    assert "algorithm.w" not in str(err.value)
    assert list_checkpoints(folder) == [first] and temp_files(folder) == []
    with pytest.raises(NonFiniteStateError):
        save_checkpoint(tmp_path / "new", 1, state, keep=1)
    assert not (tmp_path / "new").exists()


def test_non_finite_keys_ignores_integer_tensors_and_plain_values() -> None:
    state = {"n": torch.tensor([2**62]), "lr": float("nan"), "x": [torch.tensor([1.0, 2.0])]}
    assert non_finite_keys(state) == []
    assert non_finite_keys({"a": {"b": torch.tensor([float("inf")])}}) == ["a.b"]


def test_restore_falls_back_from_a_non_finite_checkpoint(tmp_path: Path, caplog) -> None:
    cfg = small_config()
    alg = CTSPPO(cfg, "cpu")
    folder = tmp_path / "ckpt"
    good = save_checkpoint(folder, 3, learner_state(cfg, 3, alg), keep=3)
    weights = {k: v.clone() for k, v in alg.policy.state_dict().items()}
    bad = learner_state(cfg, 4, alg)
    name = next(k for k, v in bad["algorithm"]["policy"].items() if v.is_floating_point())
    bad["algorithm"]["policy"][name] = torch.full_like(weights[name], float("nan"))
    torch.save(bad, checkpoint_path(folder, 4))  # as a diverged run would have written it

    with pytest.raises(NonFiniteCheckpointError, match=re.escape(f"algorithm.policy.{name}")):
        load_checkpoint(checkpoint_path(folder, 4))
    assert issubclass(NonFiniteCheckpointError, CheckpointError)
    fresh = CTSPPO(cfg, "cpu")
    with caplog.at_level("WARNING"):
        assert restore_newest(fresh, cfg, folder) == (3, good)
    assert "model_000004.pt: non-finite values" in caplog.text
    for k, v in fresh.policy.state_dict().items():
        assert torch.equal(v, weights[k]), k


def test_pruning_never_deletes_the_checkpoint_just_written(tmp_path: Path) -> None:
    folder = tmp_path / "ckpt"
    save_checkpoint(folder, 4, tiny_checkpoint(4), keep=1)
    torch.save(tiny_checkpoint(6, float("nan")), checkpoint_path(folder, 6))  # refused on load
    written = save_checkpoint(folder, 5, tiny_checkpoint(5), keep=1)
    assert [p.name for p in list_checkpoints(folder)] == ["model_000005.pt", "model_000006.pt"]
    assert load_checkpoint(written)["iteration"] == 5


# ---------------------------------------------------------------------- curriculum state
def played(cfg, slots: int, rounds: int) -> CurriculumState:
    """A state with ``slots`` slots leased to two actors, levels and counters set by
    ``rounds``."""
    st = CurriculumState(cfg)
    st.lease("a1", slots - slots // 2)
    st.lease("a2", slots // 2)
    for s in st.slots:
        s.level = (s.slot + rounds) % NUM_LEVELS
    for task in st.tasks:
        st.counters[task] = TaskCounters(episodes=3 * rounds, successes=rounds)
    return st


def layout(st: CurriculumState) -> list[tuple]:
    return [(s.slot, s.task, s.level, s.group, s.actor, s.last_actor) for s in st.slots]


@pytest.fixture
def saved_twice(tmp_path: Path) -> tuple[Path, CurriculumState, CurriculumState]:
    """A state file (newer state, 10 slots) and its ``.prev`` copy (older, 6 slots)."""
    cfg = make_config()
    path = tmp_path / "curriculum_state.json"
    older, newer = played(cfg, 6, 2), played(cfg, 10, 3)
    older.save(path)
    newer.save(path)
    return path, older, newer


def test_save_keeps_the_replaced_file_as_prev(saved_twice) -> None:
    path, older, newer = saved_twice
    assert json.loads(previous_path(path).read_text()) == older.to_dict()
    assert json.loads(path.read_text()) == newer.to_dict()
    assert temp_files(path.parent) == []


def test_restore_reads_the_current_file(saved_twice) -> None:
    path, _, newer = saved_twice
    st, said = CurriculumState.restore(path, make_config())
    assert layout(st) == layout(newer) and st.counters == newer.counters
    assert said == f"restored 10 slots (leases of 2 actors) from {path}"


CORRUPT = {
    "truncated": None,  # the first half of the real file
    "deeply-nested": b"[" * 100_000,
    "garbage": bytes(range(256)) * 8,
    "wrong-shape": json.dumps({"format": 1, "run": "x", "slots": {"0": 1}}).encode(),
    "a-list": b"[1, 2, 3]",
}


@pytest.mark.parametrize("kind", list(CORRUPT))
def test_restore_falls_back_to_prev_and_moves_the_bad_file_aside(saved_twice, kind) -> None:
    path, older, _ = saved_twice
    bad = CORRUPT[kind] or path.read_bytes()[: path.stat().st_size // 2]
    path.write_bytes(bad)
    st, said = CurriculumState.restore(path, make_config())
    assert layout(st) == layout(older) and st.counters == older.counters
    assert st.level_counts() == older.level_counts()
    assert said.startswith(f"{path} was corrupt (")
    assert said.endswith(f"restored 6 slots (leases of 2 actors) from {previous_path(path)}")
    aside = [p for p in path.parent.iterdir() if p.name.startswith(f"{path.name}.corrupt-")]
    assert len(aside) == 1 and aside[0].read_bytes() == bad
    assert re.fullmatch(r"curriculum_state\.json\.corrupt-\d{8}-\d{6}", aside[0].name)
    assert not path.exists() and previous_path(path).exists()


def test_with_both_files_bad_restore_starts_fresh(saved_twice) -> None:
    path, _, _ = saved_twice
    path.write_bytes(b"{")
    previous_path(path).write_bytes(b"\xff\xfe\x00garbage")
    st, said = CurriculumState.restore(path, make_config())
    assert st.slots == [] and st.counters == {}
    assert said.count("was corrupt") == 2 and said.endswith("starting fresh")
    names = sorted(p.name for p in path.parent.iterdir())
    assert len(names) == 2 and all(".corrupt-" in n for n in names)


def test_restore_without_files_or_with_prev_only(tmp_path: Path) -> None:
    cfg = make_config()
    path = tmp_path / "curriculum_state.json"
    st, said = CurriculumState.restore(path, cfg)
    assert st.slots == [] and said == f"no state file at {path}: starting fresh"
    older = played(cfg, 4, 1)
    older.save(previous_path(path))
    st, said = CurriculumState.restore(path, cfg)
    assert layout(st) == layout(older)
    assert said == f"no state file at {path}; restored 4 slots (leases of 2 actors) from " + str(
        previous_path(path)
    )


def test_restore_refuses_an_oversized_file(saved_twice, monkeypatch) -> None:
    path, older, _ = saved_twice
    limit = previous_path(path).stat().st_size
    assert path.stat().st_size > limit
    monkeypatch.setattr(curriculum_state, "MAX_STATE_BYTES", limit)
    st, said = CurriculumState.restore(path, make_config())
    assert layout(st) == layout(older) and f"larger than {limit} bytes" in said


def test_a_failed_state_write_keeps_both_files(saved_twice, monkeypatch) -> None:
    path = saved_twice[0]
    before = (path.read_bytes(), previous_path(path).read_bytes())

    def fsync(fd: int) -> None:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", fsync)
    with pytest.raises(WriteError):
        played(make_config(), 12, 1).save(path)
    monkeypatch.undo()
    assert (path.read_bytes(), previous_path(path).read_bytes()) == before
    assert temp_files(path.parent) == []


def test_the_pool_limit_comes_from_the_config() -> None:
    small = make_config({"cluster": {"max_slots": 5, "pool_slots": 5}})
    st = CurriculumState(small)
    assert st.max_slots == 5 and CurriculumState(make_config()).max_slots == 8192
    st.lease("a", 5)
    with pytest.raises(LeaseError):
        st.lease("b", 1)
    big = played(make_config(), 8, 0)
    back = CurriculumState.from_dict(big.to_dict(), small)
    assert len(back.slots) == 8 and back.max_slots == 8  # a larger restored pool is kept
    assert CurriculumState.from_dict(played(small, 2, 0).to_dict(), small).max_slots == 5


# ---------------------------------------------------------------------- a real full disk
@pytest.fixture
def small_disk(tmp_path: Path) -> Iterator[Path]:
    """A 256 KiB tmpfs (root only; skipped where mounting is not allowed)."""
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    disk = tmp_path / "disk"
    disk.mkdir()
    mount = ["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(disk)]
    if subprocess.run(mount, capture_output=True).returncode != 0:
        pytest.skip("cannot mount a tmpfs here")
    try:
        yield disk
    finally:
        subprocess.run(["umount", str(disk)], check=True)


def test_a_real_full_disk(small_disk: Path) -> None:
    folder = small_disk / "ckpt"
    first = save_checkpoint(folder, 1, tiny_checkpoint(1), keep=2)
    with pytest.raises(WriteError) as err:
        save_checkpoint(folder, 2, tiny_checkpoint(2, size=1 << 16), keep=2)  # 256 KiB
    assert "model_000002.pt" in str(err.value)
    assert list_checkpoints(folder) == [first] and temp_files(folder) == []
    assert torch.equal(load_checkpoint(first)["algorithm"]["w"], torch.ones(4))

    cfg = make_config({"env": {"num_envs": 2000}})  # two actors of 2000 envs below
    path = small_disk / "curriculum_state.json"
    older, newer = played(cfg, 3, 1), played(cfg, 5, 2)
    older.save(path)
    newer.save(path)
    with pytest.raises(WriteError) as err:
        played(cfg, 4000, 0).save(path)  # about 400 KiB of JSON
    assert err.value.errno == errno.ENOSPC and temp_files(small_disk) == []
    st, said = CurriculumState.restore(path, cfg)
    assert layout(st) == layout(newer) and "from" in said
    assert layout(CurriculumState.load(previous_path(path), cfg)) == layout(older)
