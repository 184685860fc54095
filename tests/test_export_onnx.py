"""ONNX export of the deployable student: file, interface, parity with PyTorch, dynamic batch."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch

from cts.config import make_config
from cts.modules.cts_policy import CTSPolicy
from services.learner.export_onnx import (
    INPUT_NAMES,
    OUTPUT_NAMES,
    check_onnx_parity,
    export_student_onnx,
    main,
)
from sim.obs_spec import NUM_ACTIONS, PROPRIO_DIM

ort = pytest.importorskip("onnxruntime")

SMALL = {
    "privileged_hidden": [64, 32],
    "heightmap_hidden": [64, 32],
    "history_hidden": [64, 32],
    "router_hidden": [64, 32],
    "expert_hidden": [64, 32],
    "critic_hidden": [64, 32],
    "gru_hidden": 32,
    "depth_channels": [4, 8, 8],
}


def _policy(blind: bool = False, seed: int = 0) -> CTSPolicy:
    """A small random policy whose proprio normaliser has non-trivial statistics."""
    cfg = make_config({"policy": {**SMALL, "blind": blind}})
    torch.manual_seed(seed)
    policy = CTSPolicy(cfg.policy, cfg.env)
    policy.train()
    data = torch.randn(2000, PROPRIO_DIM) * torch.linspace(0.3, 3.0, PROPRIO_DIM) + 1.5
    policy.proprio_norm.update(data)
    assert policy.proprio_norm.mean.abs().min() > 0.5  # the normaliser is really exercised
    assert (policy.proprio_norm.std - 1.0).abs().max() > 0.5
    return policy


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> tuple[CTSPolicy, Path]:
    policy = _policy()
    path = export_student_onnx(policy, tmp_path_factory.mktemp("onnx") / "student.onnx")
    return policy, path


def test_export_writes_valid_single_file(exported: tuple[CTSPolicy, Path]) -> None:
    policy, path = exported
    assert path.is_file()
    assert [p.name for p in path.parent.iterdir()] == [path.name]  # no external-data sidecar
    model = onnx.load(str(path))
    onnx.checker.check_model(model)
    assert [i.name for i in model.graph.input] == list(INPUT_NAMES)
    assert [o.name for o in model.graph.output] == list(OUTPUT_NAMES)
    assert any(op.domain in ("", "ai.onnx") and op.version == 18 for op in model.opset_import)
    assert "GRU" in {n.op_type for n in model.graph.node}
    assert policy.training  # the export works on a copy and leaves the policy alone


def test_parity_with_torch(exported: tuple[CTSPolicy, Path]) -> None:
    policy, path = exported
    assert check_onnx_parity(policy, path, steps=20, batch=3) < 1e-4


def test_blind_variant_exports_and_matches(tmp_path: Path) -> None:
    policy = _policy(blind=True)
    path = export_student_onnx(policy, tmp_path / "blind.onnx")
    model = onnx.load(str(path))
    onnx.checker.check_model(model)
    assert [i.name for i in model.graph.input] == list(INPUT_NAMES)
    assert "Conv" not in {n.op_type for n in model.graph.node}
    assert check_onnx_parity(policy, path, steps=20, batch=3) < 1e-4


@pytest.mark.parametrize("batch", [1, 5])
def test_dynamic_batch(exported: tuple[CTSPolicy, Path], batch: int) -> None:
    policy, path = exported
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(batch)
    g = policy.cfg.gru_hidden
    feeds = {
        "proprio": rng.standard_normal((batch, PROPRIO_DIM), dtype=np.float32),
        "history": rng.standard_normal((batch, 10, PROPRIO_DIM), dtype=np.float32),
        "depth": rng.uniform(-0.5, 0.5, (batch, 48, 64)).astype(np.float32),
        "h_in": np.zeros((1, batch, g), dtype=np.float32),
    }
    actions, h_out = session.run(list(OUTPUT_NAMES), feeds)
    assert actions.shape == (batch, NUM_ACTIONS)
    assert h_out.shape == (1, batch, g)
    assert np.isfinite(actions).all() and np.isfinite(h_out).all()
    assert check_onnx_parity(policy, path, steps=5, batch=batch, seed=batch) < 1e-4


def test_cli_exports_checkpoint(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    policy = _policy(seed=1)
    cfg = make_config({"policy": SMALL})
    checkpoint = tmp_path / "ckpt.pt"
    state = {"config": cfg.model_dump(), "algorithm": {"policy": policy.state_dict()}}
    torch.save(state, checkpoint)
    out = tmp_path / "student.onnx"
    assert main(["--checkpoint", str(checkpoint), "--out", str(out)]) == 0
    assert out.is_file()
    assert "parity OK" in capsys.readouterr().out


def test_parity_detects_a_different_normaliser(exported: tuple[CTSPolicy, Path]) -> None:
    policy, path = exported
    other = copy.deepcopy(policy)
    other.proprio_norm._mean += 0.5  # the file still holds the original statistics
    assert check_onnx_parity(other, path, steps=3, batch=2) > 1e-3
