"""Trains the PP-Tac denoiser on a pptac-synth dataset (CPU here, GPU for the paper's recipe).

    python -m pptac_policy_train.train --data DATASET --out RUN_DIR [--iterations N]
        [--batch 64] [--no-disturbance] [--time-budget-min M] [--bf16] [--threads 1]

Loss: MSE(x0_hat, x0) in the model's future units (relative to the last prefix frame by
default, docs/policy.md) + lambda * L_consist, where L_consist is the mean
squared residual fk(q_pred, R_pred, wrist_pred) - p_pred of the predicted future keypoints,
divided per component by the dataset std of p (so both terms are in normalised units). The
wrist's x, y are not in the state (constant in the synthetic data); they are taken from the
ground-truth future frames. t is uniform in 1..1000. AdamW, linear warm-up, cosine decay.

Writes RUN_DIR/checkpoint.pt (every --save-every iterations and at the end) and
RUN_DIR/train_log.jsonl (one line per --log-every iterations).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np
import torch

from . import ddpm
from .data import SynthDataset, state_slices
from .disturb import DisturbanceConfig, Disturber
from .fk import HandFK, rotation_from_6d
from .model import Denoiser, DenoiserConfig


class ConsistencyLoss:
    """Mean squared FK residual of predicted states, in units of the dataset's std of p."""

    def __init__(self, fk: HandFK, slices, p_std: torch.Tensor):
        self.fk = fk
        self.s = slices
        self.p_std = p_std.view(17, 3)

    def wrist_xy(self, states: torch.Tensor) -> torch.Tensor:
        """World x, y of the wrist [..., 2] recovered from consistent (ground-truth) states."""
        s = self.s
        q = states[..., s["q"]]
        rotation = rotation_from_6d(states[..., s["R"]])
        zero = torch.zeros_like(states[..., 0])
        wrist_points = self.fk.world(q, rotation, torch.stack([zero, zero, zero], -1))
        p = states[..., s["p"]].unflatten(-1, (17, 3))
        return (p - wrist_points)[..., :2].mean(-2)

    def __call__(self, predicted: torch.Tensor, wrist_xy: torch.Tensor) -> torch.Tensor:
        s = self.s
        q = predicted[..., s["q"]]
        rotation = rotation_from_6d(predicted[..., s["R"]])
        translation = torch.cat([wrist_xy, predicted[..., s["p_wrist"]]], -1)
        keypoints = self.fk.world(q, rotation, translation)
        p = predicted[..., s["p"]].unflatten(-1, (17, 3))
        return (((keypoints - p) / self.p_std) ** 2).mean()


def future_delta_std(data: SynthDataset, disturber, rng: np.random.Generator,
                     generator: torch.Generator, windows: int = 8192) -> torch.Tensor:
    """Per-component std [152] of future - last prefix frame over training windows, drawn
    (and disturbed) as the training draws them, floored at 1 % of the component's global std
    so that components that hardly move in a quarter second stay well scaled."""
    deltas = []
    for _ in range(windows // 256):
        prefix, future, _, _ = data.batch(rng, 256)
        if disturber is not None:
            prefix = disturber(prefix, generator)
        deltas.append((future - prefix[:, -1:]).reshape(-1, future.shape[-1]).double())
    delta = torch.cat(deltas)
    return torch.sqrt((delta ** 2).mean(0)).float()


def learning_rate(step: int, args) -> float:
    if step < args.warmup:
        return args.lr * (step + 1) / args.warmup
    progress = min(1.0, (step - args.warmup) / max(1, args.iterations - args.warmup))
    return args.lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * progress)))


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--data", required=True, type=Path)
    parser.add_argument("--heldout", type=Path, help="dataset for the periodic validation loss")
    parser.add_argument("--out", required=True, type=Path)
    parser.add_argument("--iterations", type=int, default=6000)
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--lr", type=float, default=2e-4)
    parser.add_argument("--warmup", type=int, default=200)
    parser.add_argument("--weight-decay", type=float, default=0.01)
    parser.add_argument("--lambda-consist", type=float, default=0.1)
    parser.add_argument("--no-disturbance", action="store_true",
                        help="train without the prefix disturbances (the paper's baseline)")
    parser.add_argument("--layers", type=int, default=4)
    parser.add_argument("--width", type=int, default=512)
    parser.add_argument("--heads", type=int, default=4)
    parser.add_argument("--ff-width", type=int, default=1024)
    parser.add_argument("--dropout", type=float, default=0.0)
    parser.add_argument("--future-normalisation", choices=["relative", "global"],
                        default="relative",
                        help="future states relative to the last prefix frame (default) or in "
                             "the dataset's global mean/std (docs/policy.md)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--bf16", action="store_true", help="bf16 autocast for the transformer")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--time-budget-min", type=float, default=None,
                        help="stop (and save) after this many minutes even before --iterations")
    parser.add_argument("--stop-after", type=int, default=None,
                        help="stop after this many iterations, keeping the learning-rate schedule "
                             "of --iterations (to match a run cut short by its time budget)")
    parser.add_argument("--log-every", type=int, default=50)
    parser.add_argument("--save-every", type=int, default=500)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--limit", type=int, default=None, help="use only the first N trajectories")
    return parser.parse_args(argv)


def main(argv=None):
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    device = torch.device(args.device)
    args.out.mkdir(parents=True, exist_ok=True)
    started = time.time()

    data = SynthDataset(args.data, limit=args.limit)
    heldout = SynthDataset(args.heldout, limit=500) if args.heldout else None
    mean, std = data.statistics()
    slices = state_slices()
    config = DenoiserConfig(args.layers, args.width, args.heads, args.ff_width, args.dropout,
                            future_relative=args.future_normalisation == "relative")
    fk = HandFK().to(device)
    consistency = ConsistencyLoss(fk, slices, std[slices["p"]].to(device))
    max_depth_mm = torch.from_numpy(data.component_max(slices["d_tac"]))
    disturbance = DisturbanceConfig()
    # Disturbances run on the CPU batch (before it moves to the device), with their own FK.
    disturber = None if args.no_disturbance else Disturber(disturbance, HandFK(), slices,
                                                           max_depth_mm)
    rng = np.random.default_rng(args.seed)
    generator = torch.Generator().manual_seed(args.seed)
    delta_std = torch.maximum(future_delta_std(data, disturber, rng, generator), 0.01 * std)
    model = Denoiser(config, mean, std, delta_std).to(device)
    alpha_bar = ddpm.alpha_bar_table().to(device)
    optimiser = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=args.weight_decay)
    print(f"{len(data)} trajectories, {model.parameter_count()} parameters, "
          f"disturbance {'off' if disturber is None else 'on'}, load {time.time() - started:.1f} s",
          flush=True)

    val_batch = None
    if heldout is not None:
        val_rng = np.random.default_rng(12345)
        val_batch = heldout.batch(val_rng, 256)
        val_t = torch.from_numpy(val_rng.integers(1, ddpm.STEPS + 1, 256))
        val_noise = torch.from_numpy(val_rng.standard_normal((256, 5, 152)).astype(np.float32))

    log = open(args.out / "train_log.jsonl", "a")
    history = []
    loss_sum = mse_sum = consist_sum = 0.0
    count = 0
    step = 0
    train_started = time.time()

    def save(final: bool):
        torch.save({
            "format": "pptac-policy-checkpoint-v1",
            "config": config.to_dict(),
            "state_dict": {k: v.cpu() for k, v in model.state_dict().items()},
            "disturbance": None if disturber is None else disturbance.to_dict(),
            "max_depth_mm": max_depth_mm,
            "args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
            "iterations_done": step,
            "train_seconds": time.time() - train_started,
            "trajectories": len(data),
            "history": history,
            "final": final,
        }, args.out / "checkpoint.pt")

    for step in range(args.iterations):
        if args.time_budget_min and time.time() - train_started > args.time_budget_min * 60:
            print(f"time budget reached at iteration {step}", flush=True)
            break
        if args.stop_after is not None and step >= args.stop_after:
            print(f"stopped after {step} iterations (--stop-after)", flush=True)
            break
        for group in optimiser.param_groups:
            group["lr"] = learning_rate(step, args)
        prefix, future, frame_index, depth = data.batch(rng, args.batch)
        if disturber is not None:
            prefix = disturber(prefix, generator)
        t = torch.randint(1, ddpm.STEPS + 1, (args.batch,), generator=generator)
        noise = torch.randn(future.shape, generator=generator)
        prefix, future, frame_index, depth, t, noise = (
            v.to(device) for v in (prefix, future, frame_index, depth, t, noise))
        x0 = model.normalise_future(future, prefix)
        x_t = ddpm.q_sample(x0, t, noise, alpha_bar)
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=args.bf16):
            x0_hat, _ = model(prefix, x_t, t.float(), frame_index, depth)
        x0_hat = x0_hat.float()
        mse = torch.mean((x0_hat - x0) ** 2)
        consist = consistency(model.denormalise_future(x0_hat, prefix),
                              consistency.wrist_xy(future))
        loss = mse + args.lambda_consist * consist
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        optimiser.step()
        loss_sum += loss.item()
        mse_sum += mse.item()
        consist_sum += consist.item()
        count += 1
        if (step + 1) % args.log_every == 0:
            entry = {"iteration": step + 1, "loss": loss_sum / count, "mse": mse_sum / count,
                     "consist": consist_sum / count, "lr": learning_rate(step, args),
                     "elapsed_s": round(time.time() - train_started, 1),
                     "it_per_s": round((step + 1) / (time.time() - train_started), 3)}
            if val_batch is not None and (step + 1) % (args.log_every * 4) == 0:
                model.eval()
                with torch.no_grad():
                    v_prefix, v_future, v_frame, v_depth, v_t, v_noise = (
                        v.to(device) for v in (*val_batch, val_t, val_noise))
                    v_x0 = model.normalise_future(v_future, v_prefix)
                    v_hat, _ = model(v_prefix, ddpm.q_sample(v_x0, v_t, v_noise, alpha_bar),
                                     v_t.float(), v_frame, v_depth)
                    entry["val_mse"] = torch.mean((v_hat - v_x0) ** 2).item()
                model.train()
            history.append(entry)
            log.write(json.dumps(entry) + "\n")
            log.flush()
            print(json.dumps(entry), flush=True)
            loss_sum = mse_sum = consist_sum = 0.0
            count = 0
        if (step + 1) % args.save_every == 0:
            save(False)
    else:
        step = args.iterations
    save(True)
    print(f"done: {step} iterations in {time.time() - train_started:.0f} s", flush=True)


if __name__ == "__main__":
    main()
