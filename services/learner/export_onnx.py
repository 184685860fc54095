"""Export the deployable student policy to ONNX and check it against PyTorch.

The exported graph is ``DeployedStudent``: the proprioceptive observation normaliser
(``EmpiricalNormalization``, its running mean and std frozen as constants), the student
encoder psi_s (history MLP, depth CNN unless the policy is blind, GRU, output Linear +
LayerNorm), the router and the E experts, mixed by the router's softmax weights. The GRU
state is explicit: it comes in as ``h_in`` and goes out as ``h_out``, and the caller feeds
``h_out`` back as the next ``h_in`` (zeros at an episode start). The output ``actions`` is the
action mean, i.e. the deterministic action, in the policy's action units, before the env
scales it by its action scale and adds the default joint positions. No privileged input and
no std: the teacher, the critics and the action distribution are not in the graph.

Interface (B is dynamic: 1 on the robot, N for batched evaluation; H = history length,
G = GRU width)::

    proprio [B, 45], history [B, H, 45], depth [B, 48, 64], h_in [1, B, G]
        -> actions [B, 12], h_out [1, B, G]

A blind policy keeps the ``depth`` input (ignored) so every variant has the same interface.

CLI::

    python -m services.learner.export_onnx --checkpoint PATH --out student.onnx
"""

from __future__ import annotations

import argparse
import copy
import sys
import warnings
from pathlib import Path

import numpy as np
import torch

from cts.config import RunConfig
from cts.modules.cts_policy import CTSPolicy, DeployedStudent
from sim.obs_spec import PROPRIO_DIM

INPUT_NAMES = ("proprio", "history", "depth", "h_in")
OUTPUT_NAMES = ("actions", "h_out")
OPSET = 18
PARITY_TOLERANCE = 1e-4
DEPTH_SHAPE = (48, 64)  # the paper's depth image, (height, width)
# Known-harmless warnings of the torch 2.13 dynamo exporter on this graph.
_BENIGN_WARNINGS = (
    r"The tensor attributes self\.student\.gru\._flat_weights",  # nn.GRU's weight cache
    r"# The axis name: batch will not be used",  # the one batch Dim shared by all inputs
    r"_check_is_size will be removed",
    r"`isinstance\(treespec, LeafSpec\)` is deprecated",
)


def _random_inputs(
    policy: CTSPolicy, batch: int, depth_shape: tuple[int, int], generator: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Random (proprio [B, 45], history [B, H, 45], depth [B, *depth_shape] in [-0.5, 0.5])."""
    history_len = policy.student.history[0].in_features // PROPRIO_DIM
    proprio = torch.randn(batch, PROPRIO_DIM, generator=generator)
    history = torch.randn(batch, history_len, PROPRIO_DIM, generator=generator)
    depth = torch.rand(batch, *depth_shape, generator=generator) - 0.5
    return proprio, history, depth


def _deployed(policy: CTSPolicy) -> DeployedStudent:
    """A CPU, eval-mode ``DeployedStudent`` over a deep copy of ``policy``."""
    return DeployedStudent(copy.deepcopy(policy).to("cpu")).eval()


def export_student_onnx(
    policy: CTSPolicy, path: Path, *, depth_shape: tuple[int, int] = DEPTH_SHAPE
) -> Path:
    """Write ``DeployedStudent(policy)`` to the single ONNX file ``path`` (opset 18, dynamic
    batch B): (proprio [B, 45], history [B, H, 45], depth [B, 48, 64], h_in [1, B, G]) ->
    (actions [B, 12], h_out [1, B, G]). ``depth_shape`` is (height, width) of the depth image
    (``cfg.env.observations.depth``). ``policy`` itself is left untouched; returns ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    model = _deployed(policy)
    gen = torch.Generator().manual_seed(0)
    dummy_batch = 2  # not 1: torch.export would specialise a size-1 batch
    proprio, history, depth = _random_inputs(policy, dummy_batch, depth_shape, gen)
    h_in = torch.zeros(1, dummy_batch, policy.cfg.gru_hidden)
    batch = torch.export.Dim("batch", min=1)
    dynamic_shapes = {
        "proprio": {0: batch},
        "history": {0: batch},
        "depth": {0: batch},
        "h_in": {1: batch},
    }
    with torch.no_grad(), warnings.catch_warnings():
        for message in _BENIGN_WARNINGS:
            warnings.filterwarnings("ignore", message=message)
        torch.onnx.export(
            model,
            (proprio, history, depth, h_in),
            str(path),
            dynamo=True,
            input_names=list(INPUT_NAMES),
            output_names=list(OUTPUT_NAMES),
            opset_version=OPSET,
            dynamic_shapes=dynamic_shapes,
            external_data=False,  # one self-contained file, weights included
            verbose=False,
        )
    return path


def check_onnx_parity(
    policy: CTSPolicy,
    path: Path,
    steps: int = 20,
    batch: int = 3,
    seed: int = 0,
    *,
    depth_shape: tuple[int, int] = DEPTH_SHAPE,
) -> float:
    """Max abs difference between the ONNX file (onnxruntime, CPU) and PyTorch's
    ``DeployedStudent(policy)`` over ``steps`` steps of random inputs at batch ``batch``, each
    side feeding its own ``h_out`` [1, B, G] back as its next ``h_in``; taken over the actions
    [B, 12] and the hidden states of every step."""
    import onnxruntime as ort

    model = _deployed(policy)
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    gen = torch.Generator().manual_seed(seed)
    h_torch = torch.zeros(1, batch, policy.cfg.gru_hidden)
    h_onnx = h_torch.numpy().copy()
    worst = 0.0
    for _ in range(steps):
        proprio, history, depth = _random_inputs(policy, batch, depth_shape, gen)
        with torch.inference_mode():
            a_torch, h_torch = model(proprio, history, depth, h_torch)
        feeds = {
            "proprio": proprio.numpy(),
            "history": history.numpy(),
            "depth": depth.numpy(),
            "h_in": h_onnx,
        }
        a_onnx, h_onnx = session.run(list(OUTPUT_NAMES), feeds)
        worst = max(
            worst,
            float(np.max(np.abs(a_onnx - a_torch.numpy()))),
            float(np.max(np.abs(h_onnx - h_torch.numpy()))),
        )
    return worst


def load_policy(checkpoint: Path) -> tuple[CTSPolicy, RunConfig]:
    """(``CTSPolicy``, its ``RunConfig``) rebuilt from a checkpoint dict {"config": RunConfig
    dict, "algorithm": {"policy": CTSPolicy state_dict, ...}}."""
    state = torch.load(checkpoint, map_location="cpu", weights_only=True)
    cfg = RunConfig.model_validate(state["config"])
    policy = CTSPolicy(cfg.policy, cfg.env)
    policy.load_state_dict(state["algorithm"]["policy"])
    return policy.eval(), cfg


def main(argv: list[str] | None = None) -> int:
    """Export a checkpoint's student to ONNX, check parity; exit 1 if it is >= 1e-4."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, required=True, help="learner checkpoint")
    parser.add_argument("--out", type=Path, default=Path("student.onnx"), help="ONNX file")
    parser.add_argument("--steps", type=int, default=20, help="parity check steps")
    parser.add_argument("--batch", type=int, default=3, help="parity check batch")
    args = parser.parse_args(argv)
    policy, cfg = load_policy(args.checkpoint)
    d = cfg.env.observations.depth
    out = export_student_onnx(policy, args.out, depth_shape=(d.height, d.width))
    diff = check_onnx_parity(
        policy, out, steps=args.steps, batch=args.batch, depth_shape=(d.height, d.width)
    )
    ok = diff < PARITY_TOLERANCE
    print(f"exported {out}; max |onnx - torch| over {args.steps} steps = {diff:.3e}")
    print("parity OK" if ok else f"parity FAILED (>= {PARITY_TOLERANCE:g})")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
