"""The lock files: scripts/check-lock catches a lock that no longer matches pyproject.toml,
and the CPU and GPU locks pin the same environment apart from torch's build."""

from __future__ import annotations

import re
from importlib.machinery import SourceFileLoader
from importlib.util import module_from_spec, spec_from_loader
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CPU_LOCK = ROOT / "requirements" / "cpu.lock"
GPU_LOCK = ROOT / "requirements" / "gpu.lock"
_loader = SourceFileLoader("check_lock", str(ROOT / "scripts" / "check-lock"))
check_lock = module_from_spec(spec_from_loader("check_lock", _loader))
_loader.exec_module(check_lock)


def edited_pyproject(tmp_path: Path, old: str, new: str) -> Path:
    text = (ROOT / "pyproject.toml").read_text()
    assert old in text
    path = tmp_path / "pyproject.toml"
    path.write_text(text.replace(old, new))
    return path


def test_the_committed_lock_matches_pyproject_and_the_installed_packages() -> None:
    assert check_lock.check(ROOT / "pyproject.toml", CPU_LOCK) == []


def test_a_new_dependency_missing_from_the_lock_is_named(tmp_path: Path) -> None:
    pyproject = edited_pyproject(tmp_path, '"msgpack>=1.0",', '"msgpack>=1.0",\n    "requests>=2",')
    problems = check_lock.check(pyproject, CPU_LOCK)
    assert problems == [f"requests>=2 (needed by pyproject.toml) is not pinned in {CPU_LOCK}"]


def test_a_range_that_excludes_the_pin_is_named(tmp_path: Path) -> None:
    pyproject = edited_pyproject(tmp_path, '"mujoco>=3.3"', '"mujoco>=3.3,<4"')
    problems = check_lock.check(pyproject, CPU_LOCK)
    pinned = check_lock.read_pins(CPU_LOCK)["mujoco"]
    want = f"mujoco=={pinned} does not satisfy mujoco<4,>=3.3 (needed by pyproject.toml)"
    assert problems == [want]


def test_a_dropped_dependency_leaves_pins_that_nothing_needs(tmp_path: Path) -> None:
    pyproject = edited_pyproject(tmp_path, '    "matplotlib>=3.8",\n', "")
    problems = check_lock.check(pyproject, CPU_LOCK)
    unneeded = {p.split("==")[0] for p in problems if p.endswith("needs it")}
    assert len(unneeded) == len(problems)
    assert {"matplotlib", "contourpy", "cycler", "fonttools", "kiwisolver"} <= unneeded


def test_an_installed_version_other_than_the_pin_is_named(tmp_path: Path) -> None:
    text = CPU_LOCK.read_text()
    pinned = str(check_lock.read_pins(CPU_LOCK)["msgpack"])
    lock = tmp_path / "cpu.lock"
    lock.write_text(text.replace(f"msgpack=={pinned}", "msgpack==0.1.0"))
    problems = check_lock.check(ROOT / "pyproject.toml", lock)
    assert f"msgpack {pinned} is installed, the lock pins 0.1.0" in problems


@pytest.mark.parametrize("lock", [CPU_LOCK, GPU_LOCK], ids=["cpu", "gpu"])
def test_every_pin_is_exact_and_hashed(lock: Path) -> None:
    blocks = re.split(r"\n(?=[A-Za-z0-9])", lock.read_text().split("\n", 6)[-1])
    assert len(blocks) > 50
    for block in blocks:
        assert check_lock.PIN.match(block), block.splitlines()[0]
        assert "--hash=sha256:" in block, f"{block.splitlines()[0]} has no hash"


def test_gpu_lock_differs_from_the_cpu_lock_only_in_torch_and_its_cuda_packages() -> None:
    cpu, gpu = check_lock.read_pins(CPU_LOCK), check_lock.read_pins(GPU_LOCK)
    assert str(cpu["torch"]) == str(gpu["torch"]) + "+cpu"
    cuda_only = set(gpu) - set(cpu)
    assert cuda_only and all(re.match(r"(nvidia|cuda)-|triton$", n) for n in cuda_only)
    assert set(cpu) <= set(gpu)
    assert {n for n in cpu if cpu[n] != gpu[n]} == {"torch"}
