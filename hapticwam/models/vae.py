"""A small causal video VAE: 8x spatial, 4x temporal compression (stands in for the Cosmos VAE).

A clip ``(B, T, 3, H, W)`` with ``T = 1 + 4k`` and values in [-1, 1] encodes to latents
``(B, 1 + k, C, H/8, W/8)`` (C = 16): latent 0 from the first frame alone, latent j >= 1 from
frames 4j-3 .. 4j.  The encoder is causal — latent j never sees a frame after 4j:

* every spatial operation is per frame (2-D convolutions, GroupNorm over one frame);
* three copies of frame 0's features are prepended so the first group is ``[f0, f0, f0, f0]``;
* temporal mixing is a causal 3-D convolution (kernel 3 in time, left-padded with the first
  frame) at the full frame rate, followed by stacking each group of four frames.

So a single image (T = 1) gives exactly the first latent of any clip that starts with it
(:meth:`CausalVideoVAE.encode_image`, used for scene images and for 64 x 64 gel images).
The decoder mirrors this and is causal too.  The spatial path starts with a 2 x 2
pixel-unshuffle (as the Cosmos tokenizer's wavelet patchify) to keep 64 x 64 frames cheap.

Latent normalisation: the public :meth:`encode` / :meth:`encode_image` / :meth:`decode` work in
the *model latent space* ``(z_raw - shift) / scale`` with per-channel buffers (identity until
:meth:`fit_latent_stats` is called after training), so the DiT sees roughly unit-variance
latents; :meth:`loss` trains the raw autoencoder.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as Fn
from torch import nn

from hapticwam.models.layout import LATENT_C


@dataclass(frozen=True)
class VAEConfig:
    in_channels: int = 3
    latent_channels: int = LATENT_C
    base_channels: int = 16                     # CPU default (230k parameters); raise on a GPU
    channel_mult: tuple[int, ...] = (1, 2, 2)   # after the 2x unshuffle: two stride-2 stages -> 8x
    kl_weight: float = 1e-4
    groups: int = 8

    def __post_init__(self):
        if len(self.channel_mult) != 3:
            raise ValueError(f"VAEConfig.channel_mult must have 3 entries (2x unshuffle + 2 downsamplings = 8x), "
                             f"got {self.channel_mult}")
        if any((self.base_channels * m) % self.groups for m in self.channel_mult):
            raise ValueError(f"VAEConfig.base_channels x channel_mult must be divisible by groups={self.groups}")
        if self.kl_weight < 0:
            raise ValueError(f"VAEConfig.kl_weight must be >= 0, got {self.kl_weight}")


def psnr(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """PSNR in dB of two images/videos with values in [-1, 1] (peak-to-peak 2): 10 log10(4 / MSE)."""
    mse = Fn.mse_loss(a.clamp(-1, 1).float(), b.clamp(-1, 1).float())
    return 10.0 * torch.log10(4.0 / mse.clamp_min(1e-10))


class ResBlock2d(nn.Module):
    """Per-frame residual block; input (M, C, H, W) with M = batch x frames."""

    def __init__(self, cin: int, cout: int, groups: int):
        super().__init__()
        self.norm1 = nn.GroupNorm(groups, cin)
        self.conv1 = nn.Conv2d(cin, cout, 3, padding=1)
        self.norm2 = nn.GroupNorm(groups, cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, padding=1)
        self.skip = nn.Conv2d(cin, cout, 1) if cin != cout else nn.Identity()

    def forward(self, x):
        h = self.conv1(Fn.silu(self.norm1(x)))
        h = self.conv2(Fn.silu(self.norm2(h)))
        return self.skip(x) + h


class CausalTemporalBlock(nn.Module):
    """Residual causal 3-D conv over (B, T, C, h, w): output t sees inputs t-2 .. t only."""

    def __init__(self, ch: int, groups: int, kernel_t: int = 3):
        super().__init__()
        self.pad_t = kernel_t - 1
        self.norm = nn.GroupNorm(groups, ch)                 # applied per frame: no leakage in time
        self.conv = nn.Conv3d(ch, ch, (kernel_t, 3, 3), padding=(0, 1, 1))

    def forward(self, x):  # (B, T, C, h, w) -> (B, T, C, h, w)
        B, T = x.shape[:2]
        h = Fn.silu(self.norm(x.flatten(0, 1))).unflatten(0, (B, T)).transpose(1, 2)   # (B, C, T, h, w)
        h = torch.cat([h[:, :, :1].expand(-1, -1, self.pad_t, -1, -1), h], dim=2)       # replicate-pad front
        return x + self.conv(h).transpose(1, 2)


class Encoder(nn.Module):
    def __init__(self, cfg: VAEConfig):
        super().__init__()
        c0, c1, c2 = (cfg.base_channels * m for m in cfg.channel_mult)
        g = cfg.groups
        self.conv_in = nn.Conv2d(4 * cfg.in_channels, c0, 3, padding=1)
        self.spatial = nn.Sequential(
            ResBlock2d(c0, c0, g), nn.Conv2d(c0, c1, 3, stride=2, padding=1),
            ResBlock2d(c1, c1, g), nn.Conv2d(c1, c2, 3, stride=2, padding=1),
            ResBlock2d(c2, c2, g))
        self.temporal = CausalTemporalBlock(c2, g)
        self.group = nn.Conv2d(4 * c2, c2, 1)                # stack of four frames -> one latent
        self.mid = ResBlock2d(c2, c2, g)
        self.norm_out = nn.GroupNorm(g, c2)
        self.conv_out = nn.Conv2d(c2, 2 * cfg.latent_channels, 3, padding=1)

    def forward(self, video):  # (B, T, 3, H, W) -> (B, 1 + k, 2C, H/8, W/8)
        B, T = video.shape[:2]
        x = Fn.pixel_unshuffle(video.flatten(0, 1), 2)                            # (BT, 12, H/2, W/2)
        x = self.spatial(self.conv_in(x))                                         # (BT, c2, h, w)
        x = x.unflatten(0, (B, T))                                                # (B, T, c2, h, w)
        x = torch.cat([x[:, :1].expand(-1, 3, -1, -1, -1), x], dim=1)             # (B, 4(k+1), c2, h, w)
        x = self.temporal(x)
        n = x.shape[1] // 4
        x = x.reshape(B * n, 4 * x.shape[2], *x.shape[3:])                        # (B n, 4 c2, h, w)
        x = self.mid(self.group(x))
        x = self.conv_out(Fn.silu(self.norm_out(x)))                              # (B n, 2C, h, w)
        return x.unflatten(0, (B, n))


class Decoder(nn.Module):
    def __init__(self, cfg: VAEConfig):
        super().__init__()
        c0, c1, c2 = (cfg.base_channels * m for m in cfg.channel_mult)
        g = cfg.groups
        self.conv_in = nn.Conv2d(cfg.latent_channels, c2, 3, padding=1)
        self.mid = ResBlock2d(c2, c2, g)
        self.ungroup = nn.Conv2d(c2, 4 * c2, 1)              # one latent -> four frames
        self.temporal = CausalTemporalBlock(c2, g)
        self.spatial = nn.Sequential(
            ResBlock2d(c2, c2, g), nn.Upsample(scale_factor=2, mode="nearest"), nn.Conv2d(c2, c1, 3, padding=1),
            ResBlock2d(c1, c1, g), nn.Upsample(scale_factor=2, mode="nearest"), nn.Conv2d(c1, c0, 3, padding=1),
            ResBlock2d(c0, c0, g))
        self.norm_out = nn.GroupNorm(g, c0)
        self.conv_out = nn.Conv2d(c0, 4 * cfg.in_channels, 3, padding=1)

    def forward(self, z):  # (B, n, C, h, w) -> (B, 1 + 4(n-1), 3, 8h, 8w)
        B, n = z.shape[:2]
        x = self.mid(self.conv_in(z.flatten(0, 1)))                               # (B n, c2, h, w)
        x = self.ungroup(x)                                                       # (B n, 4 c2, h, w)
        x = x.reshape(B, n * 4, x.shape[1] // 4, *x.shape[2:])[:, 3:]             # (B, T, c2, h, w)
        x = self.temporal(x)
        T = x.shape[1]
        x = self.spatial(x.flatten(0, 1))                                         # (BT, c0, H/2, W/2)
        x = Fn.pixel_shuffle(self.conv_out(Fn.silu(self.norm_out(x))), 2)        # (BT, 3, H, W)
        return x.unflatten(0, (B, T))


class CausalVideoVAE(nn.Module):
    spatial_factor = 8
    temporal_factor = 4

    def __init__(self, cfg: VAEConfig = VAEConfig()):
        super().__init__()
        self.cfg = cfg
        self.latent_channels = cfg.latent_channels
        self.encoder = Encoder(cfg)
        self.decoder = Decoder(cfg)
        self.register_buffer("shift", torch.zeros(cfg.latent_channels))          # (C,)
        self.register_buffer("scale", torch.ones(cfg.latent_channels))           # (C,)

    # --- shapes ----------------------------------------------------------------------
    @staticmethod
    def n_latents(n_frames: int) -> int:
        if n_frames < 1 or (n_frames - 1) % 4:
            raise ValueError(f"the causal VAE needs T = 1 + 4k frames, got T = {n_frames}")
        return 1 + (n_frames - 1) // 4

    def _check_video(self, video: torch.Tensor):
        if video.dim() != 5 or video.shape[2] != self.cfg.in_channels:
            raise ValueError(f"video must be (B, T, {self.cfg.in_channels}, H, W), got {tuple(video.shape)}")
        if video.shape[-1] % 8 or video.shape[-2] % 8:
            raise ValueError(f"video H, W must be multiples of 8, got {tuple(video.shape[-2:])}")
        self.n_latents(video.shape[1])

    def _norm(self, z):  # raw -> model latent space; z (..., C, h, w)
        return (z - self.shift[:, None, None]) / self.scale[:, None, None]

    def _denorm(self, z):
        return z * self.scale[:, None, None] + self.shift[:, None, None]

    # --- raw autoencoder ---------------------------------------------------------------
    def encode_raw(self, video):  # (B, T, 3, H, W) -> mean, logvar (B, 1 + k, C, H/8, W/8)
        self._check_video(video)
        mean, logvar = self.encoder(video).chunk(2, dim=2)
        return mean, logvar.clamp(-30.0, 20.0)

    def decode_raw(self, z):  # (B, n, C, h, w) -> (B, 1 + 4(n-1), 3, 8h, 8w)
        return self.decoder(z)

    # --- public, in the model latent space ----------------------------------------------
    def encode(self, video: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Posterior ``(mean, logvar)``, each (B, 1 + k, C, H/8, W/8), normalised latents."""
        mean, logvar = self.encode_raw(video)
        return self._norm(mean), logvar - 2.0 * torch.log(self.scale)[:, None, None]

    def encode_image(self, x: torch.Tensor) -> torch.Tensor:  # (B, 3, H, W) -> (B, C, H/8, W/8)
        """A single frame = the first causal latent (posterior mean)."""
        if x.dim() != 4:
            raise ValueError(f"encode_image takes (B, 3, H, W), got {tuple(x.shape)}")
        return self.encode(x[:, None])[0][:, 0]

    def decode(self, latents: torch.Tensor, n_frames: int | None = None) -> torch.Tensor:
        """(B, n, C, h, w) normalised latents -> (B, n_frames, 3, 8h, 8w); n_frames defaults to
        1 + 4(n - 1) and may drop frames of the last group (1 + 4(n - 2) < n_frames)."""
        full = 1 + 4 * (latents.shape[1] - 1)
        n_frames = full if n_frames is None else n_frames
        if not (full - 4 < n_frames <= full):
            raise ValueError(f"{latents.shape[1]} latents decode to {full} frames, not {n_frames}")
        return self.decode_raw(self._denorm(latents))[:, :n_frames]

    @torch.no_grad()
    def fit_latent_stats(self, video: torch.Tensor, eps: float = 1e-6) -> tuple[torch.Tensor, torch.Tensor]:
        """Set per-channel shift/scale so that encoded latents of ``video`` have zero mean, unit std."""
        mean, _ = self.encode_raw(video)                                          # (B, n, C, h, w)
        per_c = mean.transpose(0, 2).flatten(1)                                   # (C, B n h w)
        self.shift.copy_(per_c.mean(1))
        self.scale.copy_(per_c.std(1).clamp_min(eps))
        return self.shift.clone(), self.scale.clone()

    # --- training ------------------------------------------------------------------------
    def loss(self, video: torch.Tensor, generator: torch.Generator | None = None):
        """Reconstruction (MSE) + kl_weight * KL(q(z|x) || N(0, I)); returns (loss, metrics)."""
        mean, logvar = self.encode_raw(video)
        eps = torch.randn(mean.shape, generator=generator, dtype=mean.dtype, device=mean.device)
        z = mean + torch.exp(0.5 * logvar) * eps
        recon = self.decode_raw(z)                                                # (B, T, 3, H, W)
        rec = Fn.mse_loss(recon, video)
        kl = 0.5 * (mean.pow(2) + logvar.exp() - 1.0 - logvar).mean()
        loss = rec + self.cfg.kl_weight * kl
        return loss, {"loss": loss.item(), "rec": rec.item(), "kl": kl.item(),
                      "psnr": psnr(recon.detach(), video).item()}
