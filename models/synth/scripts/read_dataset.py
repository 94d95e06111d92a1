#!/usr/bin/env python3
"""Reads a pptac-synth dataset (format pptac-synth-npy-v1) with numpy only and checks it.

Usage: read_dataset.py DATASET_DIR [--layout models/state/state_layout.json] [--expect-count N]

Prints one line per shard and a summary; exits non-zero on the first inconsistency. This is
also the reference for the training code: `load_states(dataset_dir)` memory-maps every shard.
"""

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def fail(message):
    print(f"read_dataset.py: FAILED: {message}", file=sys.stderr)
    sys.exit(1)


def slices_of(layout):
    """{name: slice(offset, offset + length)} from a pptac-state schema."""
    return {s["name"]: slice(s["offset"], s["offset"] + s["length"]) for s in layout["slices"]}


def load_states(dataset_dir):
    """Yields (shard metadata dict, float32 array [kept, frames, 152] memory-mapped)."""
    info = json.loads((Path(dataset_dir) / "meta" / "info.json").read_text())
    for shard in info["shards"]:
        meta = json.loads((Path(dataset_dir) / shard["meta"]).read_text())
        states = np.load(Path(dataset_dir) / shard["states"], mmap_mode="r")
        yield meta, states


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("dataset_dir")
    parser.add_argument("--layout", help="state_layout.json to compare with the dataset's copy")
    parser.add_argument("--expect-count", type=int)
    args = parser.parse_args()

    root = Path(args.dataset_dir)
    info = json.loads((root / "meta" / "info.json").read_text())
    if info.get("format") != "pptac-synth-npy-v1":
        fail(f"unknown format {info.get('format')}")
    if not info.get("complete"):
        fail("dataset is not complete (run interrupted?)")
    layout = info["state_layout"]
    if args.layout:
        committed = json.loads(Path(args.layout).read_text())
        if committed != layout:
            fail(f"state layout in the dataset differs from {args.layout}")
    dim, frames = layout["dim"], info["frames"]
    if dim != 152 or info["state_dim"] != dim:
        fail(f"state dim {dim}")
    names = slices_of(layout)
    total = kept = 0
    dropped = {}
    for meta, states in load_states(root):
        if states.dtype != np.float32 or states.ndim != 3 or states.shape[1:] != (frames, dim):
            fail(f"shard {meta['shard']}: dtype {states.dtype} shape {states.shape}")
        if states.shape[0] != meta["kept"] or meta["count"] != len(meta["trajectories"]):
            fail(f"shard {meta['shard']}: {states.shape[0]} rows, metadata says {meta['kept']}")
        rows = [t["row"] for t in meta["trajectories"] if t["kept"]]
        if rows != list(range(len(rows))):
            fail(f"shard {meta['shard']}: rows not in order")
        for t in meta["trajectories"]:
            if not t["kept"]:
                dropped[t["reason"]] = dropped.get(t["reason"], 0) + 1
        if not np.isfinite(states).all():
            fail(f"shard {meta['shard']}: non-finite states")
        if len(states):
            rotation = states[:, :, names["R"]].astype(np.float64)
            norms = np.linalg.norm(rotation.reshape(-1, 2, 3), axis=2)
            if np.abs(norms - 1).max() > 1e-5:
                fail(f"shard {meta['shard']}: 6D rotation columns not unit ({np.abs(norms - 1).max()})")
            if states[:, :, names["d_tac"]].min() < 0:
                fail(f"shard {meta['shard']}: negative d_tac")
            depth = np.array([t["target_depth_mm"] for t in meta["trajectories"] if t["kept"]])
            reached = states[:, :, names["d_tac"]].mean(axis=1)
            depth_error = np.abs(reached - depth).max()
        else:
            depth_error = 0.0
        print(
            f"shard {meta['shard']}: indices {meta['first_index']}..{meta['first_index'] + meta['count']}, "
            f"states {states.shape} {states.dtype}, worst mean |d_tac - target| {depth_error:.3f} mm"
        )
        total += meta["count"]
        kept += meta["kept"]
    if args.expect_count is not None and total != args.expect_count:
        fail(f"{total} trajectories, expected {args.expect_count}")
    if info["summary"]["kept"] != kept or info["summary"]["total"] != total:
        fail("summary in info.json disagrees with the shards")
    print(f"OK: {total} trajectories, {kept} kept, dropped {dropped}, frames {frames}, state dim {dim}")


if __name__ == "__main__":
    main()
