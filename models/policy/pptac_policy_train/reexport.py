"""Re-exports a committed model's weights through the current graph, without its checkpoint.

    python -m pptac_policy_train.reexport --model-dir models/policy/trained/default

Training checkpoints are not committed; the exported fp32 ONNX holds every weight. This reads
them back into a `Denoiser` (the sidecar gives its size and normalisation), checks that the
rebuilt model reproduces both the committed ONNX and the committed fixture's PyTorch outputs,
then writes policy.onnx, policy_int8.onnx and fixture.json again with `export`'s functions,
on the fixture's own inputs and noise. The sidecars keep their training summary; only the
export differences in them are brought up to date. Use it when the graph changes but the
function does not (model.py's `encoder_layer_for_queries`): a change of the function shows
as a fixture mismatch and nothing is written. It reads graphs with each layer's packed
query/key/value projection (the exports before the trimmed last layer); on a graph it cannot
map it names the weights it lacks and writes nothing.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import onnx
import torch
from onnx import numpy_helper

from . import ddpm
from .export import (INPUTS, example_inputs, export_onnx, quantise, run_onnx, sample_with_noise,
                     session)
from .model import FUTURE, PREFIX, STATE_DIM, Denoiser, DenoiserConfig

#: Largest difference accepted between the rebuilt model and what was committed (float32
#: reassociation between PyTorch and ONNX Runtime is ~2e-6 on this model).
TOLERANCE = 1e-4


def weights_from_onnx(path: Path) -> dict[str, torch.Tensor]:
    """The parameters and buffers of an exported denoiser, by PyTorch name.

    The exporter keeps most under their own names; a weight it pre-transposed for a MatMul
    is named after the bias its product is added to (`...bias` -> `...weight`)."""
    model = onnx.load(path)
    graph = model.graph
    values = {init.name: numpy_helper.to_array(init) for init in graph.initializer}
    adds = {}
    for node in graph.node:
        if node.op_type == "Add":
            for name in node.input:
                adds.setdefault(name, []).append(node)
    state = {name: torch.from_numpy(value.copy()) for name, value in values.items()}
    for node in graph.node:
        if node.op_type != "MatMul" or node.input[1] not in values:
            continue
        biases = [name for add in adds.get(node.output[0], []) for name in add.input
                  if name.endswith("bias") and name in values]
        if len(biases) == 1:
            weight_name = biases[0][: -len("bias")] + "weight"
            state[weight_name] = torch.from_numpy(values[node.input[1]].T.copy())
    return state


def rebuild(model_dir: Path) -> Denoiser:
    sidecar = json.loads((model_dir / "policy.json").read_text())
    model = Denoiser(DenoiserConfig(**sidecar["denoiser"]))
    state = weights_from_onnx(model_dir / "policy.onnx")
    wanted = model.state_dict()
    missing = sorted(set(wanted) - set(state))
    if missing:
        raise SystemExit(f"{model_dir / 'policy.onnx'} lacks weights for {missing}")
    model.load_state_dict({name: state[name] for name in wanted})
    model.eval()
    return model


def fixture_inputs(fixture: dict):
    call = fixture["calls"][0]
    batch = call["batch"]
    shapes = {"prefix_state": (batch, PREFIX, STATE_DIM), "x_t": (batch, FUTURE, STATE_DIM),
              "diffusion_step": (batch,), "frame_index": (batch,), "target_depth_mm": (batch, 4)}
    return tuple(torch.tensor(call["inputs"][name], dtype=torch.float32).reshape(shapes[name])
                 for name in INPUTS)


def max_diff(a, b) -> float:
    return float(np.abs(np.asarray(a, dtype=np.float64).ravel()
                        - np.asarray(b, dtype=np.float64).ravel()).max())


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--model-dir", required=True, type=Path)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    model_dir = args.model_dir
    fp32_path, int8_path = model_dir / "policy.onnx", model_dir / "policy_int8.onnx"
    fixture_path = model_dir / "fixture.json"
    fixture = json.loads(fixture_path.read_text()) if fixture_path.is_file() else None

    model = rebuild(model_dir)
    if fixture is None:
        # The sidecar's held-out prefix twice, with export's random rest (batch 2).
        example = json.loads((model_dir / "policy.json").read_text())["example"]
        prefix = torch.tensor(example["prefix_state"], dtype=torch.float32)[None].repeat(2, 1, 1)
        call_args = example_inputs(2, torch.Generator().manual_seed(7), prefix)
    else:
        call_args = fixture_inputs(fixture)
    with torch.no_grad():
        torch_out = [o.numpy() for o in model(*call_args)]
    committed = run_onnx(session(fp32_path), call_args)
    against_onnx = max(max_diff(a, b) for a, b in zip(torch_out, committed))
    against_fixture = 0.0
    if fixture is not None:
        call = fixture["calls"][0]
        against_fixture = max(max_diff(torch_out[0], call["x0"]),
                              max_diff(torch_out[1], call["future_state"]))
    print(f"rebuilt model vs committed ONNX {against_onnx:.2e}"
          + ("" if fixture is None else f", vs fixture {against_fixture:.2e}"))
    if max(against_onnx, against_fixture) > TOLERANCE:
        raise SystemExit("the rebuilt model is not the committed one: nothing written")

    export_onnx(model, fp32_path, call_args)
    quantise(fp32_path, int8_path)
    fp32_out = run_onnx(session(fp32_path), call_args)
    int8_out = run_onnx(session(int8_path), call_args)
    fp32_diff = max(max_diff(a, b) for a, b in zip(torch_out, fp32_out))
    int8_diff = max_diff(torch_out[0], int8_out[0])
    print(f"onnxruntime fp32 vs torch: max |diff| {fp32_diff:.2e}; int8 x0 vs torch: {int8_diff:.3e}")
    if fp32_diff > TOLERANCE:
        raise SystemExit(f"fp32 export differs from torch by {fp32_diff}")

    if fixture is not None:
        rewrite_fixture(model, fixture, fixture_path, torch_out)

    for path in (fp32_path, int8_path):
        sidecar_path = path.with_suffix(".json")
        sidecar = json.loads(sidecar_path.read_text())
        sidecar["training"]["onnx_fp32_max_abs_diff"] = fp32_diff
        sidecar["training"]["onnx_int8_x0_max_abs_diff"] = int8_diff
        sidecar_path.write_text(json.dumps(sidecar, indent=1) + "\n")
    print(f"re-exported {fp32_path} ({fp32_path.stat().st_size / 1e6:.1f} MB) and "
          f"{int8_path} ({int8_path.stat().st_size / 1e6:.1f} MB)")


def rewrite_fixture(model: Denoiser, fixture: dict, path: Path, torch_out) -> None:
    """The fixture's PyTorch outputs from `model`, on its own inputs and recorded noise."""
    call = fixture["calls"][0]
    sample = fixture["sample"]
    prefix = torch.tensor(sample["prefix_state"], dtype=torch.float32).reshape(1, PREFIX, STATE_DIM)
    noise = torch.tensor(sample["noise"], dtype=torch.float32).reshape(-1, 1, FUTURE, STATE_DIM)
    with torch.no_grad():
        x0, future = sample_with_noise(
            model, prefix, torch.tensor([float(sample["frame_index"])]),
            torch.tensor([sample["target_depth_mm"]], dtype=torch.float32), noise,
            ddpm.alpha_bar_table())
    sampling_diff = max_diff(future, sample["future_state"])
    print(f"10-call sampling vs fixture: {sampling_diff:.2e}")
    if sampling_diff > TOLERANCE:
        raise SystemExit(f"the 10-call sampling differs from the fixture by {sampling_diff}")
    call["x0"] = torch_out[0].ravel().tolist()
    call["future_state"] = torch_out[1].ravel().tolist()
    sample["x0"] = x0.ravel().tolist()
    sample["future_state"] = future.ravel().tolist()
    path.write_text(json.dumps(fixture) + "\n")


if __name__ == "__main__":
    main()
