"""The PP-Tac denoiser: an encoder-only transformer over 11 tokens (MDM style, predicts x0).

Tokens (width `width`, 512 in the paper):
  0      conditioning: MLP([sinusoidal(t) (128), sinusoidal(frame index) (32), d_bar_tac / 3 mm (4)])
  1..5   prefix states (clean, normalised by the dataset mean/std), linear 152 -> width
  6..10  noisy future states x_t (future normalisation, below), the same linear projection
plus a learned absolute positional embedding per token slot (11 x width). Then `layers`
pre-norm encoder layers (heads, feed-forward `ff_width`, GELU, no dropout by default), a final
LayerNorm and a linear width -> 152 on the five future tokens: the clean future x0 (normalised).

Future normalisation (`future_relative`): with it off, future states are normalised like the
prefix, (x - mean) / std over the whole dataset. With it on (this project's default), they are
normalised relative to the last prefix frame, (x_k - x_prefix[-1]) / delta_std, with
delta_std the per-component spread of that difference in the training windows. The model still
predicts the clean future states x0 (their normalised form); what changes is the unit: a joint
moves ~0.005 rad in a quarter second but ranges over ~0.5 rad in the data, so in global units
the motion the policy has to get right is a hundredth of a unit and a short CPU run cannot
resolve it. The diffusion (noise, re-noising) runs in these units; the ONNX interface is the
same either way.

All inputs are float32 so the Rust side feeds one element type:
  prefix_state     [B, 5, 152]  raw state (physical units, docs/state.md)
  x_t              [B, 5, 152]  noisy future, normalised units
  diffusion_step   [B]          t in 1..1000 (float)
  frame_index      [B]          trajectory frame index of the first future frame (0..95)
  target_depth_mm  [B, 4]       d_bar_tac, thumb/index/middle/ring
Outputs:
  x0               [B, 5, 152]  predicted clean future, normalised (what the sampler re-noises)
  future_state     [B, 5, 152]  the same in physical units (see "Future normalisation")
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
from torch import nn

STATE_DIM = 152
PREFIX = 5
FUTURE = 5
STEP_EMBED = 128
FRAME_EMBED = 32
DEPTH_SCALE_MM = 3.0
MAX_FRAME_INDEX = 100.0


@dataclass
class DenoiserConfig:
    """Size of the denoiser (paper: 4 layers, width 512, 4 heads)."""
    layers: int = 4
    width: int = 512
    heads: int = 4
    ff_width: int = 1024
    dropout: float = 0.0
    future_relative: bool = False

    def to_dict(self):
        return asdict(self)


def sinusoidal(value: torch.Tensor, dims: int, max_period: float) -> torch.Tensor:
    """Transformer-style sinusoidal embedding of a float [B] -> [B, dims]."""
    half = dims // 2
    exponent = torch.arange(half, dtype=torch.float32, device=value.device) / half
    frequencies = torch.exp(-math.log(max_period) * exponent)
    angles = value.float().unsqueeze(-1) * frequencies
    return torch.cat([torch.sin(angles), torch.cos(angles)], dim=-1)


def encoder_layer_for_queries(layer: nn.TransformerEncoderLayer, tokens: torch.Tensor,
                              first_query: int) -> torch.Tensor:
    """`layer(tokens)[:, first_query:]` without the work for the other tokens' outputs.

    A pre-norm encoder layer's output for a token needs every token's keys and values but
    only that token's query, attention output projection and feed-forward. The last layer's
    outputs are read only for the five future tokens, so computing them alone is the same
    function with 10 % fewer multiply-adds per denoiser call (the int8 loop's cost on CPUs
    without VNNI, docs/policy.md). Batch-first, norm_first layers only (the ones built here).
    """
    normed = layer.norm1(tokens)
    queries = normed[:, first_query:]
    attended = layer.self_attn(queries, normed, normed, need_weights=False)[0]
    x = tokens[:, first_query:] + layer.dropout1(attended)
    feed_forward = layer.linear2(layer.dropout(layer.activation(layer.linear1(layer.norm2(x)))))
    return x + layer.dropout2(feed_forward)


class Denoiser(nn.Module):
    """x0-predicting denoiser; `mean`/`std` [152] are the dataset statistics (buffers)."""

    def __init__(self, config: DenoiserConfig, mean: torch.Tensor | None = None,
                 std: torch.Tensor | None = None, delta_std: torch.Tensor | None = None):
        super().__init__()
        self.config = config
        self.state_dim = STATE_DIM
        self.prefix = PREFIX
        self.future = FUTURE
        width = config.width
        self.register_buffer("mean", torch.zeros(STATE_DIM) if mean is None else mean.float())
        self.register_buffer("std", torch.ones(STATE_DIM) if std is None else std.float())
        self.register_buffer("delta_std",
                             torch.ones(STATE_DIM) if delta_std is None else delta_std.float())
        self.condition = nn.Sequential(
            nn.Linear(STEP_EMBED + FRAME_EMBED + 4, width), nn.SiLU(), nn.Linear(width, width))
        self.state_in = nn.Linear(STATE_DIM, width)
        self.position = nn.Parameter(torch.randn(1 + PREFIX + FUTURE, width) * 0.02)
        # One freshly initialised layer each (nn.TransformerEncoder would deep-copy one layer's
        # initial weights into all of them).
        self.layers = nn.ModuleList([
            nn.TransformerEncoderLayer(width, config.heads, config.ff_width, config.dropout,
                                       activation="gelu", batch_first=True, norm_first=True)
            for _ in range(config.layers)
        ])
        self.norm = nn.LayerNorm(width)
        self.state_out = nn.Linear(width, STATE_DIM)

    def normalise(self, state: torch.Tensor) -> torch.Tensor:
        return (state - self.mean) / self.std

    def denormalise(self, state: torch.Tensor) -> torch.Tensor:
        return state * self.std + self.mean

    def normalise_future(self, future: torch.Tensor, prefix: torch.Tensor) -> torch.Tensor:
        """Raw future states [B, 5, 152] -> the diffusion's units, given the raw prefix."""
        if self.config.future_relative:
            return (future - prefix[:, -1:]) / self.delta_std
        return self.normalise(future)

    def denormalise_future(self, x0: torch.Tensor, prefix: torch.Tensor) -> torch.Tensor:
        """Inverse of `normalise_future`: physical units."""
        if self.config.future_relative:
            return x0 * self.delta_std + prefix[:, -1:]
        return self.denormalise(x0)

    def forward(self, prefix_state, x_t, diffusion_step, frame_index, target_depth_mm):
        condition = torch.cat([
            sinusoidal(diffusion_step, STEP_EMBED, 10000.0),
            sinusoidal(frame_index, FRAME_EMBED, 1000.0),
            target_depth_mm / DEPTH_SCALE_MM,
        ], dim=-1)
        tokens = torch.cat([
            self.condition(condition).unsqueeze(1),
            self.state_in(self.normalise(prefix_state)),
            self.state_in(x_t),
        ], dim=1) + self.position
        for layer in self.layers[:-1]:
            tokens = layer(tokens)
        future_tokens = encoder_layer_for_queries(self.layers[-1], tokens, 1 + PREFIX)
        x0 = self.state_out(self.norm(future_tokens))
        return x0, self.denormalise_future(x0, prefix_state)

    def parameter_count(self) -> int:
        return sum(p.numel() for p in self.parameters())
