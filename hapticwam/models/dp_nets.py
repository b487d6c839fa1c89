"""Diffusion Policy's networks (Chi et al. 2023): a GroupNorm ResNet image encoder and the ConditionalUnet1D.

As ``real-stanford/diffusion_policy`` (``model/diffusion/conditional_unet1d.py``) and its LeRobot
port (SpatialSoftmax keypoints, GroupNorm with channels // 16 groups replacing BatchNorm, which
the EMA breaks), sized for this project's 64 x 64 images.
"""
from __future__ import annotations

import math
from typing import TYPE_CHECKING

import torch
import torch.nn.functional as Fn
from torch import nn

if TYPE_CHECKING:
    from hapticwam.models.diffusion_policy import DPConfig


def image_to_unit(rgb: torch.Tensor) -> torch.Tensor:
    """uint8 (..., H, W, 3) -> float (..., 3, H, W) in [-1, 1]."""
    return rgb.float().movedim(-1, -3) / 127.5 - 1.0


# --- image encoder ---------------------------------------------------------------------------
def _gn(c: int) -> nn.GroupNorm:
    return nn.GroupNorm(max(1, c // 16), c)


class BasicBlock(nn.Module):
    """ResNet BasicBlock with GroupNorm: conv3x3-GN-ReLU-conv3x3-GN + shortcut, ReLU."""

    def __init__(self, c_in: int, c_out: int, stride: int):
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.norm1 = _gn(c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.norm2 = _gn(c_out)
        self.short = (nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride, bias=False), _gn(c_out))
                      if stride != 1 or c_in != c_out else nn.Identity())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = Fn.relu(self.norm1(self.conv1(x)))
        return Fn.relu(self.norm2(self.conv2(h)) + self.short(x))


class SpatialSoftmax(nn.Module):
    """Keypoints (Finn et al.; robomimic / LeRobot): 1x1 conv to K maps, softmax over H*W, expected (x, y)."""

    def __init__(self, c_in: int, hw: tuple[int, int], n_keypoints: int):
        super().__init__()
        h, w = hw
        self.proj = nn.Conv2d(c_in, n_keypoints, 1)
        ys, xs = torch.meshgrid(torch.linspace(-1, 1, h), torch.linspace(-1, 1, w), indexing="ij")
        self.register_buffer("grid", torch.stack([xs.reshape(-1), ys.reshape(-1)], -1), persistent=False)  # (HW, 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        f = self.proj(x).flatten(2)                            # (N, K, HW)
        return (f.softmax(-1) @ self.grid).flatten(1)          # (N, 2K)


class ImageEncoder(nn.Module):
    """Small ResNet for 64 x 64 RGB: stem conv s2, stages of BasicBlocks (s2 from the second), pooling."""

    def __init__(self, cfg: DPConfig):
        super().__init__()
        c0 = cfg.enc_channels[0]
        self.stem = nn.Sequential(nn.Conv2d(3, c0, 3, 2, 1, bias=False), _gn(c0), nn.ReLU())
        blocks, c_in = [], c0
        for i, c in enumerate(cfg.enc_channels):
            for j in range(cfg.enc_blocks):
                blocks.append(BasicBlock(c_in, c, stride=2 if (i > 0 and j == 0) else 1))
                c_in = c
        self.blocks = nn.Sequential(*blocks)
        down = 2 ** len(cfg.enc_channels)
        hw = (math.ceil(cfg.image_size[0] / down), math.ceil(cfg.image_size[1] / down))
        if cfg.pool == "spatial_softmax":
            self.pool = SpatialSoftmax(c_in, hw, cfg.n_keypoints)
            pooled = 2 * cfg.n_keypoints
        else:
            self.pool = nn.Sequential(nn.AdaptiveAvgPool2d(1), nn.Flatten())
            pooled = c_in
        self.out = nn.Linear(pooled, cfg.image_feature_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(N, 3, H, W) in [-1, 1] -> (N, image_feature_dim)."""
        return Fn.relu(self.out(self.pool(self.blocks(self.stem(x)))))


def random_shift(x: torch.Tensor, pad: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """DrQ-style augmentation: replicate-pad by ``pad`` and crop back at a random offset per image.

    ``x`` (N, C, H, W); the same offset for every frame of one sample is the caller's choice
    (pass the frames of a sample as channels).
    """
    if pad == 0:
        return x
    n, _, h, w = x.shape
    xp = Fn.pad(x, (pad, pad, pad, pad), mode="replicate")
    off = torch.randint(0, 2 * pad + 1, (n, 2), generator=generator, device="cpu").tolist()
    return torch.stack([xp[i, :, dy:dy + h, dx:dx + w] for i, (dy, dx) in enumerate(off)])


# --- the noise model: ConditionalUnet1D ----------------------------------------------------
class SinusoidalPosEmb(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.dim = dim

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        freq = torch.exp(torch.arange(half, device=t.device) * (-math.log(10000.0) / (half - 1)))
        arg = t.float()[:, None] * freq[None]                  # (B, half)
        return torch.cat([arg.sin(), arg.cos()], -1)           # (B, dim)


class Conv1dBlock(nn.Sequential):
    """Conv1d -> GroupNorm -> Mish."""

    def __init__(self, c_in: int, c_out: int, k: int, n_groups: int):
        super().__init__(nn.Conv1d(c_in, c_out, k, padding=k // 2), nn.GroupNorm(n_groups, c_out), nn.Mish())


class CondResBlock1D(nn.Module):
    """Two Conv1dBlocks with FiLM (scale, bias) from ``cond`` between them, plus a residual."""

    def __init__(self, c_in: int, c_out: int, cond_dim: int, k: int, n_groups: int):
        super().__init__()
        self.block1 = Conv1dBlock(c_in, c_out, k, n_groups)
        self.block2 = Conv1dBlock(c_out, c_out, k, n_groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * c_out))
        self.res = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """x (B, C_in, T), cond (B, cond_dim) -> (B, C_out, T)."""
        scale, bias = self.film(cond)[..., None].chunk(2, dim=1)   # (B, C_out, 1) each
        h = self.block1(x) * scale + bias
        return self.block2(h) + self.res(x)


class ConditionalUnet1D(nn.Module):
    """Chi et al.'s temporal U-Net: (B, T, A) noisy chunk, (B,) step, (B, C) obs -> (B, T, A) epsilon."""

    def __init__(self, action_dim: int, global_cond_dim: int, down_dims: tuple[int, ...],
                 kernel_size: int, n_groups: int, step_embed_dim: int):
        super().__init__()
        d = step_embed_dim
        self.step_encoder = nn.Sequential(SinusoidalPosEmb(d), nn.Linear(d, 4 * d), nn.Mish(), nn.Linear(4 * d, d))
        cond = d + global_cond_dim
        dims = [action_dim, *down_dims]
        in_out = list(zip(dims[:-1], dims[1:]))
        blk = lambda a, b: CondResBlock1D(a, b, cond, kernel_size, n_groups)   # noqa: E731
        self.down = nn.ModuleList()
        for i, (a, b) in enumerate(in_out):
            last = i == len(in_out) - 1
            self.down.append(nn.ModuleList([blk(a, b), blk(b, b),
                                            nn.Identity() if last else nn.Conv1d(b, b, 3, 2, 1)]))
        self.mid = nn.ModuleList([blk(dims[-1], dims[-1]), blk(dims[-1], dims[-1])])
        self.up = nn.ModuleList()
        for a, b in reversed(in_out[1:]):
            self.up.append(nn.ModuleList([blk(2 * b, a), blk(a, a), nn.ConvTranspose1d(a, a, 4, 2, 1)]))
        self.final = nn.Sequential(Conv1dBlock(down_dims[0], down_dims[0], kernel_size, n_groups),
                                   nn.Conv1d(down_dims[0], action_dim, 1))

    def forward(self, x: torch.Tensor, t: torch.Tensor, global_cond: torch.Tensor) -> torch.Tensor:
        c = torch.cat([self.step_encoder(t), global_cond], -1)  # (B, d + C)
        h = x.transpose(1, 2)                                   # (B, A, T)
        skips = []
        for res1, res2, down in self.down:
            h = res2(res1(h, c), c)                             # (B, D_i, T / 2^i)
            skips.append(h)
            h = down(h)
        for m in self.mid:
            h = m(h, c)                                         # (B, D_last, T / 2^(L-1))
        for res1, res2, up in self.up:
            h = torch.cat([h, skips.pop()], 1)                  # (B, 2 D_i, .)
            h = up(res2(res1(h, c), c))                         # (B, D_{i-1}, 2 .)
        return self.final(h).transpose(1, 2)                    # (B, T, A)
