"""Exports a trained checkpoint to ONNX (fp32 and dynamic int8), with sidecars and fixture.

    python -m pptac_policy_train.export --checkpoint RUN/checkpoint.pt --heldout DATASET \
        --out models/policy/trained/<name> [--fixture]

Writes OUT/policy.onnx (opset 20, dynamo exporter, weights inside the file, dynamic batch),
OUT/policy_int8.onnx (onnxruntime quantize_dynamic, QInt8 weights), a sidecar `.json` beside
each (format pptac-policy-v1: schedule, normalisation, training summary, one held-out example
input), and with --fixture OUT/fixture.json: PyTorch outputs of two denoiser calls (batch 2)
and of a whole 10-call sampling with recorded noise, for the Rust equality tests.
Normalisation is inside the graph: `prefix_state` in physical units, `x_t`/`x0` in the
model's future units (relative to the last prefix frame for `future_relative` models, model.py),
`future_state` = x0 in physical units.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
from onnx import numpy_helper
from onnx.reference import ReferenceEvaluator
import torch
from onnxruntime.quantization import QuantType, quantize_dynamic

from . import ddpm
from .data import SynthDataset
from .model import Denoiser, DenoiserConfig, FUTURE, PREFIX, STATE_DIM

INPUTS = ["prefix_state", "x_t", "diffusion_step", "frame_index", "target_depth_mm"]
OUTPUTS = ["x0", "future_state"]
ALPHA_BAR_CHECK_STEPS = [1, 100, 500, 900, 1000]


def load_checkpoint(path: Path) -> tuple[Denoiser, dict]:
    checkpoint = torch.load(path, map_location="cpu", weights_only=False)
    model = Denoiser(DenoiserConfig(**checkpoint["config"]))
    state = dict(checkpoint["state_dict"])
    # Checkpoints from before the relative future normalisation have no delta_std (unused).
    state.setdefault("delta_std", torch.ones(STATE_DIM))
    model.load_state_dict(state)
    model.eval()
    return model, checkpoint


def example_inputs(batch: int, generator: torch.Generator, prefix=None):
    if prefix is None:
        prefix = torch.randn(batch, PREFIX, STATE_DIM, generator=generator)
    return (prefix.float(),
            torch.randn(batch, FUTURE, STATE_DIM, generator=generator),
            torch.randint(1, ddpm.STEPS + 1, (batch,), generator=generator).float(),
            torch.randint(1, 96, (batch,), generator=generator).float(),
            torch.rand(batch, 4, generator=generator) * 3)


def export_onnx(model: Denoiser, path: Path, args) -> None:
    torch.backends.mha.set_fastpath_enabled(False)
    batch = torch.export.Dim("batch")
    program = torch.onnx.export(
        model, args, dynamo=True, external_data=False, opset_version=20,
        input_names=INPUTS, output_names=OUTPUTS,
        dynamic_shapes=tuple({0: batch} for _ in INPUTS))
    program.save(str(path), external_data=False)
    onnx.save(fold_weight_ops(onnx.load(path)), path)


def fold_weight_ops(model: onnx.ModelProto) -> onnx.ModelProto:
    """Replaces every node computed from initializers alone by its result.

    The exporter leaves some weight arithmetic in the graph (the last layer's packed
    projection split into its query and key/value parts, transposes); quantize_dynamic
    quantises only matrix products whose weight is an initializer.
    """
    graph = model.graph
    values = {init.name: numpy_helper.to_array(init) for init in graph.initializer}
    folded = []
    for node in graph.node:
        inputs = [name for name in node.input if name]
        if inputs and all(name in values for name in inputs):
            results = ReferenceEvaluator(node).run(None, {name: values[name] for name in inputs})
            for name, value in zip(node.output, results):
                values[name] = value
                graph.initializer.append(numpy_helper.from_array(value, name))
            folded.append(node)
    for node in folded:
        graph.node.remove(node)
    used = {name for node in graph.node for name in node.input} | {o.name for o in graph.output}
    for init in [init for init in graph.initializer if init.name not in used]:
        graph.initializer.remove(init)
    return model


def quantise(fp32_path: Path, int8_path: Path) -> None:
    # The dynamo exporter's value_info trips quantize_dynamic's shape inference; drop it
    # (ONNX Runtime re-infers shapes on load).
    model = onnx.load(fp32_path)
    del model.graph.value_info[:]
    clean = int8_path.with_suffix(".clean.onnx")
    onnx.save(model, clean)
    # The state's input projection (152 -> width) stays float: quantised, it alone moves the
    # predicted joint angles by 0.0007 rad more (0.0032 against fp32 instead of 0.0025), for
    # 2 % of the multiply-adds.
    shapes = {init.name: tuple(init.dims) for init in model.graph.initializer}
    input_projection = [node.name for node in model.graph.node if node.op_type == "MatMul"
                        and shapes.get(node.input[1], ())[:1] == (STATE_DIM,)]
    quantize_dynamic(clean, int8_path, weight_type=QuantType.QInt8,
                     nodes_to_exclude=input_projection)
    clean.unlink()


def session(path: Path) -> ort.InferenceSession:
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


def run_onnx(sess: ort.InferenceSession, args) -> list[np.ndarray]:
    return sess.run(OUTPUTS, {name: a.numpy() for name, a in zip(INPUTS, args)})


def sample_with_noise(step_fn, prefix, frame_index, depth, noise, alpha_bar):
    """The accelerated sampler with recorded noise [calls, B, 5, 152] (same order as the
    Rust sampler: x_T first, then one draw per re-noising). step_fn(prefix, x_t, t, i, d)
    returns (x0, future_state) as torch tensors."""
    calls = noise.shape[0]
    batch = prefix.shape[0]
    x0 = future = None
    for n, t in enumerate(ddpm.accelerated_steps(ddpm.STEPS, calls)):
        if n == 0:
            x_t = noise[0]
        else:
            a = alpha_bar[t].float()
            x_t = a.sqrt() * x0 + (1 - a).sqrt() * noise[n]
        x0, future = step_fn(prefix, x_t, torch.full((batch,), float(t)), frame_index, depth)
    return x0, future


def heldout_example(heldout: SynthDataset, row: int = 0, start: int = 40):
    prefix, _, frame_index, depth = heldout.windows(np.array([row]), np.array([start]))
    return prefix[0], float(frame_index[0]), depth[0]


def sidecar(model: Denoiser, checkpoint: dict, weights: str, example, losses: dict) -> dict:
    alpha_bar = ddpm.alpha_bar_table()
    prefix, frame_index, depth = example
    history = checkpoint.get("history", [])
    last = history[-1] if history else {}
    return {
        "format": "pptac-policy-v1",
        "weights": weights,
        "state_dim": STATE_DIM,
        "prefix_frames": PREFIX,
        "future_frames": FUTURE,
        "state_layout_version": 1,
        "diffusion_steps": ddpm.STEPS,
        "schedule": "cosine",
        "cosine_s": ddpm.COSINE_S,
        "alpha_bar_check": {str(t): float(alpha_bar[t]) for t in ALPHA_BAR_CHECK_STEPS},
        "sampler_calls": 10,
        "inputs": INPUTS,
        "outputs": OUTPUTS,
        "denoiser": checkpoint["config"],
        "mean": model.mean.tolist(),
        "std": model.std.tolist(),
        # With `denoiser.future_relative`, x_t/x0 are (future - last prefix frame) / this.
        "future_delta_std": model.delta_std.tolist(),
        "training": {
            "iterations": checkpoint["iterations_done"],
            "train_seconds": round(checkpoint["train_seconds"], 1),
            "trajectories": checkpoint["trajectories"],
            "disturbance": checkpoint["disturbance"],
            "args": checkpoint["args"],
            "final_log": last,
            **losses,
        },
        "example": {"prefix_state": prefix.tolist(), "frame_index": int(frame_index),
                    "target_depth_mm": depth.tolist()},
    }


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--checkpoint", required=True, type=Path)
    parser.add_argument("--heldout", required=True, type=Path)
    parser.add_argument("--out", required=True, type=Path)
    parser.add_argument("--fixture", action="store_true")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    args.out.mkdir(parents=True, exist_ok=True)

    model, checkpoint = load_checkpoint(args.checkpoint)
    heldout = SynthDataset(args.heldout, limit=200)
    generator = torch.Generator().manual_seed(7)
    # Real prefixes (batch 2) so that the graph sees realistic magnitudes.
    rows, starts = np.array([3, 11]), np.array([20, 60])
    real_prefix = heldout.windows(rows, starts)[0]
    trace_args = example_inputs(2, generator, real_prefix)

    fp32_path = args.out / "policy.onnx"
    int8_path = args.out / "policy_int8.onnx"
    export_onnx(model, fp32_path, trace_args)
    quantise(fp32_path, int8_path)

    with torch.no_grad():
        torch_out = [o.numpy() for o in model(*trace_args)]
    fp32_out = run_onnx(session(fp32_path), trace_args)
    int8_out = run_onnx(session(int8_path), trace_args)
    fp32_diff = max(float(np.abs(a - b).max()) for a, b in zip(torch_out, fp32_out))
    int8_diff = float(np.abs(torch_out[0] - int8_out[0]).max())
    print(f"onnxruntime fp32 vs torch: max |diff| {fp32_diff:.2e}; int8 x0 vs torch: {int8_diff:.3e}")
    if fp32_diff > 1e-4:
        raise SystemExit(f"fp32 export differs from torch by {fp32_diff}")

    example = heldout_example(heldout)
    losses = {"onnx_fp32_max_abs_diff": fp32_diff, "onnx_int8_x0_max_abs_diff": int8_diff}
    for path, weights in ((fp32_path, "fp32"), (int8_path, "int8-dynamic")):
        path.with_suffix(".json").write_text(
            json.dumps(sidecar(model, checkpoint, weights, example, losses), indent=1) + "\n")

    if args.fixture:
        alpha_bar = ddpm.alpha_bar_table()
        prefix, frame_index, depth = example
        noise = torch.randn(10, 1, FUTURE, STATE_DIM, generator=generator)
        with torch.no_grad():
            x0, future = sample_with_noise(model, prefix[None], torch.tensor([frame_index]),
                                           depth[None], noise, alpha_bar)
        fixture = {
            "format": "pptac-policy-fixture-v1",
            "model": "policy.onnx",
            "calls": [{
                "inputs": {name: a.flatten().tolist() for name, a in zip(INPUTS, trace_args)},
                "batch": 2,
                "x0": torch_out[0].flatten().tolist(),
                "future_state": torch_out[1].flatten().tolist(),
            }],
            "sample": {
                "prefix_state": prefix.flatten().tolist(),
                "frame_index": int(frame_index),
                "target_depth_mm": depth.tolist(),
                "noise": noise.flatten().tolist(),
                "x0": x0.flatten().tolist(),
                "future_state": future.flatten().tolist(),
            },
        }
        (args.out / "fixture.json").write_text(json.dumps(fixture) + "\n")
        print(f"fixture written to {args.out / 'fixture.json'}")
    print(f"exported {fp32_path} ({fp32_path.stat().st_size / 1e6:.1f} MB) and "
          f"{int8_path} ({int8_path.stat().st_size / 1e6:.1f} MB)")


if __name__ == "__main__":
    main()
