"""The paper's data disturbances on the prefix states (x_prefix), for robustness.

Each is applied to a random subset of the batch (probabilities in `DisturbanceConfig`); the
future states (the target) stay clean. Disturbed joint angles and wrist poses move the
prefix's keypoints p by the FK difference, so the prefix stays kinematically consistent.

1. **gamma noise**: Gaussian noise on gamma = (q, wrist rotation, wrist height) of every
   prefix frame (sensor/tracking noise).
2. **amplified drift** (rising or falling terrain): one Gaussian offset of gamma drawn for the
   first frame and applied growing over later frames: frame j gets (j + 1) * delta. Unlike
   measurement noise, a drift moves the hand relative to the terrain, so each dome's d_tac
   changes with it: a dome apex lowered by dz presses dz deeper (clamped to 0 .. the dataset
   maximum). This is what teaches the policy to answer a depth error: the clean future, which
   holds the target depth, is the way back.
3. **stuck fingers**: 2..5 consecutive prefix frames frozen (each a copy of the block's first
   frame, all rates zero) with d_tac set to its maximum (the dataset's per-finger maximum).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch

from .fk import HandFK, rotation_from_6d


@dataclass
class DisturbanceConfig:
    """Probabilities and scales (radians, metres)."""
    p_gamma_noise: float = 0.4
    q_noise_rad: float = 0.01
    rotation_noise_rad: float = 0.01
    height_noise_m: float = 0.001
    p_drift: float = 0.3
    q_drift_rad: float = 0.003
    rotation_drift_rad: float = 0.002
    height_drift_m: float = 0.0003
    p_freeze: float = 0.2

    def to_dict(self):
        return asdict(self)


def _rotation_vector_matrix(w: torch.Tensor) -> torch.Tensor:
    """exp([w]x) for rotation vectors w [..., 3]."""
    angle = w.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    axis = w / angle
    x, y, z = axis.unbind(-1)
    zero = torch.zeros_like(x)
    skew = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).view(*w.shape[:-1], 3, 3)
    sin = torch.sin(angle)[..., None]
    cos = torch.cos(angle)[..., None]
    eye = torch.eye(3, dtype=w.dtype).expand_as(skew)
    return eye + sin * skew + (1 - cos) * (skew @ skew)


# Keypoint index of each dome apex in d_tac order (thumb, index, middle, ring): the keypoints
# run per finger in bus order (index, middle, ring, thumb), the apex fourth (docs/state.md).
TIP_KEYPOINT_FOR_DEPTH = [15, 3, 7, 11]


class Disturber:
    """Applies the three disturbances to raw prefix states [B, 5, 152]."""

    def __init__(self, config: DisturbanceConfig, fk: HandFK, slices: dict[str, slice],
                 max_depth_mm: torch.Tensor):
        self.config = config
        self.fk = fk
        self.s = slices
        self.max_depth_mm = max_depth_mm

    def _move_gamma(self, prefix, mask, dq, dw, dh, move_depth=False):
        """Adds dq [B,F,16], world rotation vectors dw [B,F,3], dh [B,F] where mask [B]; with
        `move_depth`, d_tac follows the vertical motion of each dome apex."""
        s = self.s
        q = prefix[..., s["q"]]
        rotation = rotation_from_6d(prefix[..., s["R"]])
        height = prefix[..., s["p_wrist"]][..., 0]
        m = mask[:, None].to(prefix.dtype)
        new_q = q + dq * m[..., None]
        new_rotation = _rotation_vector_matrix(dw * m[..., None]) @ rotation
        new_height = height + dh * m
        zero = torch.zeros_like(height)
        before = self.fk.world(q, rotation, torch.stack([zero, zero, height], -1))
        after = self.fk.world(new_q, new_rotation, torch.stack([zero, zero, new_height], -1))
        out = prefix.clone()
        out[..., s["q"]] = new_q
        out[..., s["R"]] = torch.cat([new_rotation[..., :, 0], new_rotation[..., :, 1]], -1)
        out[..., s["p_wrist"]] = new_height[..., None]
        out[..., s["p"]] = prefix[..., s["p"]] + (after - before).flatten(-2)
        if move_depth:
            apex_dz_mm = (after - before)[..., TIP_KEYPOINT_FOR_DEPTH, 2] * 1e3
            out[..., s["d_tac"]] = torch.minimum(
                (prefix[..., s["d_tac"]] - apex_dz_mm).clamp_min(0.0), self.max_depth_mm)
        return out

    def __call__(self, prefix: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        c = self.config
        batch, frames, _ = prefix.shape

        def chance(p):
            return torch.rand(batch, generator=generator) < p

        def normal(*shape):
            return torch.randn(*shape, generator=generator)

        mask = chance(c.p_gamma_noise)
        if mask.any():
            prefix = self._move_gamma(prefix, mask, normal(batch, frames, 16) * c.q_noise_rad,
                                      normal(batch, frames, 3) * c.rotation_noise_rad,
                                      normal(batch, frames) * c.height_noise_m)
        mask = chance(c.p_drift)
        if mask.any():
            growth = torch.arange(1, frames + 1, dtype=prefix.dtype)[None, :, None]
            prefix = self._move_gamma(prefix, mask, normal(batch, 1, 16) * c.q_drift_rad * growth,
                                      normal(batch, 1, 3) * c.rotation_drift_rad * growth,
                                      (normal(batch, 1, 1) * c.height_drift_m * growth)[..., 0],
                                      move_depth=True)
        mask = chance(c.p_freeze)
        if mask.any():
            prefix = prefix.clone()
            s = self.s
            for b in torch.nonzero(mask).flatten().tolist():
                length = int(torch.randint(2, frames + 1, (1,), generator=generator))
                start = int(torch.randint(0, frames - length + 1, (1,), generator=generator))
                frozen = prefix[b, start].clone()
                for name in ("p_dot", "q_dot", "Omega", "p_wrist_dot"):
                    frozen[s[name]] = 0
                frozen[s["d_tac"]] = self.max_depth_mm
                prefix[b, start:start + length] = frozen
        return prefix

