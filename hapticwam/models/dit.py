"""The video DiT backbone: self-attention, cross-attention to task text, MLP, adaLN-Zero per frame.

A latent sequence of F frames (each ``(C, h, w)`` = (16, 8, 8)) is patchified into
T = (h / patch) * (w / patch) tokens per frame, N = F * T tokens in all.  Every frame carries
its own noise level tau (0 for clean observation frames), so the adaLN modulation of a token
comes from the timestep embedding of *its frame's* tau.  Each block's self-attention accepts

* a boolean mask ``(N, N)`` (True = may attend; the layout's structural mask), entering the
  pre-softmax scores as 0 / -inf, and
* an additive key bias ``key_bias_scale[l] * key_bias[:, None, None, :]`` — this is how ACC's
  typed bias mu_l * b(p) * g on haptic keys (paper Eq. acc-bias) enters every block.

Token positions: a fixed 2-D sin-cos code inside a frame; a fixed 1-D sin-cos code of the
frame's *time* (see :func:`frame_times`); a learned frame-type embedding.  Using time rather
than the sequence index keeps the video/contact/action codes identical in the teacher (14
frames) and the student (12 frames) and in backbone pretraining (4 frames).

The noise process lives apart, in :mod:`hapticwam.models.flow`.  :class:`VideoBackbone` is the
narrow interface the world-action model relies on, so that a real Cosmos-Predict2.5 DiT could
be dropped in on a GPU machine.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Protocol, Sequence, runtime_checkable

import numpy as np
import torch
import torch.nn.functional as Fn
from torch import nn

from hapticwam.models import layout as L
from hapticwam.models.flow import RectifiedFlow

# Frame times in latent steps of 1 s (4 video frames at 4 Hz); actions pack 4 steps at 10 Hz.
ACTION_FRAME_S = L.ACTIONS_PER_FRAME / 10.0
TIME_RESOLUTION = 10.0   # sin-cos positions are times in units of 0.1 s


@dataclass(frozen=True)
class DiTConfig:
    width: int = 128
    depth: int = 6
    heads: int = 4
    patch: int = 2
    latent_channels: int = L.LATENT_C
    latent_hw: tuple[int, int] = (L.LATENT_H, L.LATENT_W)
    text_dim: int = 128
    mlp_ratio: float = 4.0
    n_frame_types: int = L.N_FRAME_TYPES
    max_frames: int = 16

    def __post_init__(self):
        if self.width % self.heads:
            raise ValueError(f"DiTConfig.width ({self.width}) must be divisible by heads ({self.heads})")
        if self.width % 4:
            raise ValueError(f"DiTConfig.width must be a multiple of 4 (2-D sin-cos code), got {self.width}")
        h, w = self.latent_hw
        if h % self.patch or w % self.patch:
            raise ValueError(f"DiTConfig.latent_hw {self.latent_hw} must be divisible by patch {self.patch}")
        if self.depth < 1 or self.max_frames < 1:
            raise ValueError(f"DiTConfig.depth and max_frames must be >= 1, got {self.depth}, {self.max_frames}")

    @property
    def tokens_per_frame(self) -> int:
        return (self.latent_hw[0] // self.patch) * (self.latent_hw[1] // self.patch)


DIT_SIZES: dict[str, DiTConfig] = {
    "tiny": DiTConfig(width=128, depth=6, heads=4),      # CPU / CI
    "small": DiTConfig(width=384, depth=12, heads=6),    # DiT-S-like, GPU
    "base": DiTConfig(width=768, depth=12, heads=12),    # DiT-B-like, GPU
}


def dit_config(size: str, **overrides) -> DiTConfig:
    if size not in DIT_SIZES:
        raise ValueError(f"unknown DiT size {size!r}; expected one of {sorted(DIT_SIZES)}")
    return dataclasses.replace(DIT_SIZES[size], **overrides)


@runtime_checkable
class VideoBackbone(Protocol):
    """What the world-action model needs from a video backbone (a Cosmos DiT could implement it).

    ``forward(frames (B,F,C,h,w), tau (B,F), frame_types (F,) long, text (B,L,text_dim),
    attn_mask (N,N) bool | None, key_bias (B,N) | None, key_bias_scale (depth,) | None,
    return_attn=False) -> (velocity (B,F,C,h,w), hidden (B,F,T,width))``, plus a third
    element, the per-block attention weights ``[(B, heads, N, N)] * depth``, when
    ``return_attn`` is true.  Block l adds ``key_bias_scale[l] * key_bias`` to the scores of
    every query on each key (a ``key_bias`` without scales is added unscaled in every block).
    """
    depth: int
    width: int
    latent_channels: int
    latent_hw: tuple[int, int]
    tokens_per_frame: int

    def forward(self, frames: torch.Tensor, tau: torch.Tensor, frame_types: torch.Tensor,
                text: torch.Tensor, attn_mask: torch.Tensor | None = None,
                key_bias: torch.Tensor | None = None, key_bias_scale: torch.Tensor | None = None,
                return_attn: bool = False, mod_offsets: Sequence[torch.Tensor] | None = None): ...


# --- embeddings -------------------------------------------------------------------------

def modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    return x * (1 + scale) + shift


def sincos_1d(dim: int, pos: np.ndarray) -> np.ndarray:  # (M,) -> (M, dim)
    omega = 1.0 / 10000 ** (np.arange(dim // 2, dtype=np.float64) / (dim / 2.0))
    out = np.asarray(pos, dtype=np.float64).reshape(-1)[:, None] * omega[None]
    return np.concatenate([np.sin(out), np.cos(out)], axis=1)


def sincos_2d(dim: int, gh: int, gw: int) -> np.ndarray:  # (gh * gw, dim), row-major
    yy, xx = np.meshgrid(np.arange(gh, dtype=np.float64), np.arange(gw, dtype=np.float64), indexing="ij")
    return np.concatenate([sincos_1d(dim // 2, yy), sincos_1d(dim // 2, xx)], axis=1)


def frame_times(frame_types: torch.Tensor) -> torch.Tensor:  # (F,) long -> (F,) float, seconds
    """Time of each frame relative to the anchor: observations 0; the k-th video and contact
    frame k + 1 (the end of its 1 s latent step, where the +1/+2/+3 s contact targets lie);
    the k-th action frame (k + 1) * 0.4 s (the last of its four 10 Hz actions)."""
    times = torch.zeros(frame_types.shape[0], dtype=torch.float32)
    counts: dict[int, int] = {}
    for i, t in enumerate(frame_types.tolist()):
        k = counts.get(t, 0)
        counts[t] = k + 1
        if t in (L.VIDEO, L.CONTACT):
            times[i] = float(k + 1)
        elif t == L.ACTION:
            times[i] = (k + 1) * ACTION_FRAME_S
    return times


class TimestepEmbedder(nn.Module):
    """tau in [0, 1] -> sinusoidal features of 1000 * tau -> MLP -> (.., width)."""

    def __init__(self, width: int, freq_dim: int = 256):
        super().__init__()
        self.freq_dim = freq_dim
        self.mlp = nn.Sequential(nn.Linear(freq_dim, width), nn.SiLU(), nn.Linear(width, width))

    def forward(self, tau: torch.Tensor) -> torch.Tensor:  # (M,) -> (M, width)
        half = self.freq_dim // 2
        freqs = torch.exp(-math.log(10000.0) * torch.arange(half, device=tau.device, dtype=torch.float32) / half)
        args = (1000.0 * tau.float())[:, None] * freqs[None]                      # (M, half)
        emb = torch.cat([torch.cos(args), torch.sin(args)], dim=-1)               # (M, freq_dim)
        return self.mlp(emb.to(self.mlp[0].weight.dtype))


# --- attention ---------------------------------------------------------------------------

def _attend(q, k, v, bias, return_attn):  # q (B,H,N,d), k/v (B,H,M,d), bias (B|1,1,N,M) | None
    if not return_attn:
        return Fn.scaled_dot_product_attention(q, k, v, attn_mask=bias), None
    scores = (q @ k.transpose(-2, -1)) / math.sqrt(q.shape[-1])                   # (B, H, N, M)
    if bias is not None:
        scores = scores + bias
    attn = scores.softmax(dim=-1)                                                 # (B, H, N, M)
    return attn @ v, attn


class SelfAttention(nn.Module):
    def __init__(self, width: int, heads: int):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(width, 3 * width)
        self.proj = nn.Linear(width, width)

    def forward(self, x, bias=None, return_attn=False):  # x (B, N, W), bias (B|1, 1, N, N)
        B, N, W = x.shape
        qkv = self.qkv(x).view(B, N, 3, self.heads, W // self.heads).permute(2, 0, 3, 1, 4)
        q, k, v = qkv[0], qkv[1], qkv[2]                                          # (B, H, N, d)
        out, attn = _attend(q, k, v, bias, return_attn)                           # (B, H, N, d)
        return self.proj(out.transpose(1, 2).reshape(B, N, W)), attn              # (B, N, W)


class CrossAttention(nn.Module):
    def __init__(self, width: int, heads: int, ctx_dim: int):
        super().__init__()
        self.heads = heads
        self.q = nn.Linear(width, width)
        self.kv = nn.Linear(ctx_dim, 2 * width)
        self.proj = nn.Linear(width, width)

    def forward(self, x, ctx):  # x (B, N, W), ctx (B, L, ctx_dim)
        B, N, W = x.shape
        d = W // self.heads
        q = self.q(x).view(B, N, self.heads, d).transpose(1, 2)                    # (B, H, N, d)
        kv = self.kv(ctx).view(B, ctx.shape[1], 2, self.heads, d).permute(2, 0, 3, 1, 4)
        out = Fn.scaled_dot_product_attention(q, kv[0], kv[1])                    # (B, H, N, d)
        return self.proj(out.transpose(1, 2).reshape(B, N, W))                    # (B, N, W)


_GELU_C0 = math.sqrt(2.0 / math.pi)
_GELU_C1 = _GELU_C0 * 0.044715


def gelu_tanh_inference(x: torch.Tensor) -> torch.Tensor:
    """``gelu(x, approximate="tanh")`` = 0.5 x (1 + tanh(c0 x + c1 x^3)) by in-place ops on one new
    buffer: the same function (to float rounding, ~5e-7) but about 1.7x faster on CPU than
    torch's kernel at the DiT's sizes (``python -m hapticwam.bench replan``).  No autograd."""
    u = torch.addcmul(torch.full((), _GELU_C0, dtype=x.dtype, device=x.device), x, x, value=_GELU_C1)
    return u.mul_(x).tanh_().add_(1.0).mul_(x).mul_(0.5)


class Mlp(nn.Module):
    def __init__(self, width: int, hidden: int):
        super().__init__()
        self.fc1 = nn.Linear(width, hidden)
        self.act = nn.GELU(approximate="tanh")
        self.fc2 = nn.Linear(hidden, width)

    def forward(self, x, fast: bool = False):
        """``fast`` (no autograd; :attr:`DiT.fast_inference`): the in-place GELU."""
        if fast and not torch.compiler.is_compiling():
            return self.fc2(gelu_tanh_inference(self.fc1(x)))              # inference: in-place GELU
        return self.fc2(self.act(self.fc1(x)))


_UNIT_AFFINE: dict = {}


def _unit_affine(width: int, dtype, device) -> tuple[torch.Tensor, torch.Tensor]:
    key = (width, dtype, device)
    if key not in _UNIT_AFFINE:
        _UNIT_AFFINE[key] = (torch.ones(width, dtype=dtype, device=device),
                             torch.zeros(width, dtype=dtype, device=device))
    return _UNIT_AFFINE[key]


class DiTBlock(nn.Module):
    """adaLN-Zero block: x += g1 * SA(mod(x)); x += g2 * CA(mod(x), text); x += g3 * MLP(mod(x))."""

    def __init__(self, cfg: DiTConfig):
        super().__init__()
        W = cfg.width
        self.norm1 = nn.LayerNorm(W, elementwise_affine=False, eps=1e-6)
        self.attn = SelfAttention(W, cfg.heads)
        self.norm2 = nn.LayerNorm(W, elementwise_affine=False, eps=1e-6)
        self.cross = CrossAttention(W, cfg.heads, cfg.text_dim)
        self.norm3 = nn.LayerNorm(W, elementwise_affine=False, eps=1e-6)
        self.mlp = Mlp(W, int(W * cfg.mlp_ratio))
        self.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(W, 9 * W))

    def forward(self, x, c, text, bias=None, return_attn=False, mod_offset=None, fast: bool = False):
        # x (B, F, T, W) tokens; c (B, F, W) per-frame conditioning; text (B, L, text_dim);
        # mod_offset (B, F, 9 W) | None: added to this block's adaLN output (DiT.forward);
        # fast: no autograd, the in-place path (DiT.forward passes DiT.fast_inference under no_grad)
        mod = self.modulation(c, mod_offset)
        if fast and not return_attn:
            return self._forward_inference(x, mod, text, bias), None
        return self.forward_reference(x, mod, text, bias, return_attn, fast_mlp=fast)

    def modulation(self, c, offset=None):  # (B, F, W) -> 9 x (B, F, 1, W): shift, scale, gate of SA, CA, MLP
        m = self.adaLN_modulation(c)
        if offset is not None:
            m = m + offset.to(m.dtype)
        return m[:, :, None].chunk(9, dim=-1)

    def forward_reference(self, x, mod, text, bias=None, return_attn=False, fast_mlp: bool = False):
        """The block as written (training path; what :mod:`hapticwam.models.compiled` traces);
        ``mod``: the nine ``(B, F, 1, W)`` adaLN chunks; ``fast_mlp``: the in-place GELU (the
        attention maps of a fast no-autograd forward, ``return_attn``)."""
        B, F, T, W = x.shape
        sh1, sc1, g1, sh2, sc2, g2, sh3, sc3, g3 = mod
        h, attn = self.attn(modulate(self.norm1(x), sh1, sc1).reshape(B, F * T, W), bias, return_attn)
        x = x + g1 * h.view(B, F, T, W)
        h = self.cross(modulate(self.norm2(x), sh2, sc2).reshape(B, F * T, W), text)
        x = x + g2 * h.view(B, F, T, W)
        x = x + g3 * self.mlp(modulate(self.norm3(x), sh3, sc3), fast=fast_mlp)
        return x, attn                                                            # (B, F, T, W)

    def _forward_inference(self, x, mod, text, bias):
        """The same function without autograd: modulation as one ``addcmul``, residual updates
        in place on ``x`` (a tensor this block's caller owns)."""
        B, F, T, W = x.shape
        sh1, sc1, g1, sh2, sc2, g2, sh3, sc3, g3 = mod
        one, zero = _unit_affine(W, x.dtype, x.device)

        def norm(y):  # = norm1/2/3(y): the affine kernel with unit weights is the faster one on CPU
            return Fn.layer_norm(y, (W,), one, zero, self.norm1.eps)

        h, _ = self.attn(torch.addcmul(sh1, norm(x), 1 + sc1).view(B, F * T, W), bias)
        x.addcmul_(g1, h.view(B, F, T, W))
        h = self.cross(torch.addcmul(sh2, norm(x), 1 + sc2).view(B, F * T, W), text)
        x.addcmul_(g2, h.view(B, F, T, W))
        x.addcmul_(g3, self.mlp(torch.addcmul(sh3, norm(x), 1 + sc3), fast=True))
        return x                                                                  # (B, F, T, W)


class FinalLayer(nn.Module):
    def __init__(self, cfg: DiTConfig):
        super().__init__()
        W = cfg.width
        self.norm_final = nn.LayerNorm(W, elementwise_affine=False, eps=1e-6)
        self.linear = nn.Linear(W, cfg.patch * cfg.patch * cfg.latent_channels)
        self.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(W, 2 * W))

    def forward(self, x, c, offset=None):  # x (B, F, T, W), c (B, F, W) -> (B, F, T, p*p*C)
        m = self.adaLN_modulation(c)
        if offset is not None:                  # (B, F, 2 W), DiT.forward's mod_offsets[-1]
            m = m + offset.to(m.dtype)
        shift, scale = m[:, :, None].chunk(2, dim=-1)
        return self.linear(modulate(self.norm_final(x), shift, scale))


# --- the network -------------------------------------------------------------------------

class DiT(nn.Module):
    def __init__(self, cfg: DiTConfig = DiTConfig()):
        super().__init__()
        self.cfg = cfg
        self.depth, self.width = cfg.depth, cfg.width
        self.latent_channels, self.latent_hw = cfg.latent_channels, tuple(cfg.latent_hw)
        self.patch = cfg.patch
        self.grid = (cfg.latent_hw[0] // cfg.patch, cfg.latent_hw[1] // cfg.patch)
        self.tokens_per_frame = self.grid[0] * self.grid[1]
        self.x_embedder = nn.Conv2d(cfg.latent_channels, cfg.width, cfg.patch, stride=cfg.patch)
        self.t_embedder = TimestepEmbedder(cfg.width)
        self.type_embed = nn.Embedding(cfg.n_frame_types, cfg.width)
        self.register_buffer("pos_spatial", torch.from_numpy(
            sincos_2d(cfg.width, *self.grid)).float(), persistent=False)             # (T, W)
        self.blocks = nn.ModuleList([DiTBlock(cfg) for _ in range(cfg.depth)])
        self.final_layer = FinalLayer(cfg)
        self._time_code_cache: dict = {}                                          # frame-time sin-cos codes
        self._bias_cache: tuple | None = None                                     # see _cached_attn_biases
        # inference (no autograd) takes the in-place block path (DiTBlock._forward_inference,
        # gelu_tanh_inference) and reuses attention biases across Euler steps; False: the
        # training-path forward under no_grad (the reference ``python -m hapticwam.bench replan`` times)
        self.fast_inference = True
        self.initialize_weights()

    def initialize_weights(self):
        def _basic(m):
            if isinstance(m, nn.Linear):
                nn.init.xavier_uniform_(m.weight)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
        self.apply(_basic)
        w = self.x_embedder.weight.data                                           # like nn.Linear
        nn.init.xavier_uniform_(w.view(w.shape[0], -1))
        nn.init.zeros_(self.x_embedder.bias)
        nn.init.normal_(self.type_embed.weight, std=0.02)
        nn.init.normal_(self.t_embedder.mlp[0].weight, std=0.02)
        nn.init.normal_(self.t_embedder.mlp[2].weight, std=0.02)
        for block in self.blocks:                                                 # adaLN-Zero
            nn.init.zeros_(block.adaLN_modulation[-1].weight)
            nn.init.zeros_(block.adaLN_modulation[-1].bias)
        nn.init.zeros_(self.final_layer.adaLN_modulation[-1].weight)
        nn.init.zeros_(self.final_layer.adaLN_modulation[-1].bias)
        nn.init.zeros_(self.final_layer.linear.weight)
        nn.init.zeros_(self.final_layer.linear.bias)

    # --- helpers ---------------------------------------------------------------------
    def patchify(self, frames: torch.Tensor) -> torch.Tensor:  # (B, F, C, h, w) -> (B, F, T, W)
        B, F = frames.shape[:2]
        x = self.x_embedder(frames.flatten(0, 1))                                 # (B*F, W, gh, gw)
        return x.flatten(2).transpose(1, 2).reshape(B, F, self.tokens_per_frame, self.width)

    def unpatchify(self, x: torch.Tensor) -> torch.Tensor:  # (B, F, T, p*p*C) -> (B, F, C, h, w)
        B, F = x.shape[:2]
        p, C, (gh, gw) = self.patch, self.latent_channels, self.grid
        x = x.reshape(B, F, gh, gw, p, p, C)
        return torch.einsum("bfhwpqc->bfchpwq", x).reshape(B, F, C, gh * p, gw * p)

    def embed_positions(self, frame_types: torch.Tensor) -> torch.Tensor:  # (F,) -> (F, T, W)
        key = (tuple(frame_types.tolist()), self.pos_spatial.device, self.pos_spatial.dtype)
        pos_t = self._time_code_cache.get(key)
        if pos_t is None:                                                         # once per layout
            times = frame_times(frame_types.cpu()).numpy() * TIME_RESOLUTION
            pos_t = torch.from_numpy(sincos_1d(self.width, times)).to(self.pos_spatial)  # (F, W)
            self._time_code_cache[key] = pos_t
        typ = self.type_embed(frame_types)                                        # (F, W)
        return self.pos_spatial[None] + (pos_t + typ)[:, None]                    # (F, T, W)

    def _cached_attn_biases(self, B, N, attn_mask, key_bias, key_bias_scale, dtype, device, fast: bool):
        """:meth:`_attn_biases`, reused on the ``fast`` path (no autograd) while the same mask /
        key-bias tensors come back unchanged (every Euler step of a replan passes the same ones).
        The cache holds the tensors themselves, so an identity match cannot be a freed tensor's
        recycled id."""
        if not fast:
            self._bias_cache = None
            return self._attn_biases(B, N, attn_mask, key_bias, key_bias_scale, dtype, device)
        inputs = (attn_mask, key_bias, key_bias_scale)
        versions = tuple(None if t is None else t._version for t in inputs) + (B, N, dtype, device)
        hit = self._bias_cache
        if hit is not None and hit[1] == versions and all(a is b for a, b in zip(hit[0], inputs)):
            return hit[2]
        biases = self._attn_biases(B, N, attn_mask, key_bias, key_bias_scale, dtype, device)
        self._bias_cache = (inputs, versions, biases)
        return biases

    def _attn_biases(self, B, N, attn_mask, key_bias, key_bias_scale, dtype, device):
        """Per-block additive score terms, each (B|1, 1, N, N) or None."""
        base = None
        if attn_mask is not None:
            if tuple(attn_mask.shape) != (N, N) or attn_mask.dtype != torch.bool:
                raise ValueError(f"attn_mask must be bool ({N}, {N}), got {attn_mask.dtype} {tuple(attn_mask.shape)}")
            base = torch.zeros(N, N, dtype=dtype, device=device).masked_fill(~attn_mask.to(device), float("-inf"))
            base = base[None, None]                                               # (1, 1, N, N)
        if key_bias is None:
            return [base] * self.depth
        if tuple(key_bias.shape) != (B, N):
            raise ValueError(f"key_bias must be ({B}, {N}), got {tuple(key_bias.shape)}")
        if key_bias_scale is None:
            key_bias_scale = torch.ones(self.depth, dtype=dtype, device=device)
        if tuple(key_bias_scale.shape) != (self.depth,):
            raise ValueError(f"key_bias_scale must be ({self.depth},), got {tuple(key_bias_scale.shape)}")
        kb = key_bias.to(dtype)[:, None, None, :]                                 # (B, 1, 1, N)
        out = []
        for l in range(self.depth):
            b = key_bias_scale[l].to(dtype) * kb                                  # (B, 1, 1, N)
            out.append(b if base is None else base + b)                           # (B, 1, N|1, N)
        return out

    # --- forward ---------------------------------------------------------------------
    def forward(self, frames, tau, frame_types, text, attn_mask=None, key_bias=None,
                key_bias_scale=None, return_attn=False, mod_offsets=None):
        # frames (B, F, C, h, w); tau (B, F); frame_types (F,) long; text (B, L, text_dim);
        # mod_offsets: depth tensors (B, F, 9 W) and one (B, F, 2 W), added to each block's and the
        # final layer's adaLN output -- a trainable conditioning path beside the frozen adaLN
        # (ModelConfig.state_film); None: off
        B, F, C, h, w = frames.shape
        if (C, h, w) != (self.latent_channels, *self.latent_hw):
            raise ValueError(f"frames must be (B, F, {self.latent_channels}, {self.latent_hw[0]}, "
                             f"{self.latent_hw[1]}), got {tuple(frames.shape)}")
        if F > self.cfg.max_frames:
            raise ValueError(f"{F} frames exceed DiTConfig.max_frames = {self.cfg.max_frames}")
        if tuple(tau.shape) != (B, F) or tuple(frame_types.shape) != (F,):
            raise ValueError(f"tau must be ({B}, {F}) and frame_types ({F},), got "
                             f"{tuple(tau.shape)} and {tuple(frame_types.shape)}")
        T, N = self.tokens_per_frame, F * self.tokens_per_frame
        x = self.patchify(frames) + self.embed_positions(frame_types)[None]       # (B, F, T, W)
        c = self.t_embedder(tau.reshape(-1)).view(B, F, self.width)               # (B, F, W)
        if mod_offsets is not None:
            want = [(B, F, 9 * self.width)] * self.depth + [(B, F, 2 * self.width)]
            got = [tuple(o.shape) for o in mod_offsets]
            if got != want:
                raise ValueError(f"mod_offsets must be {self.depth} x (B, F, 9 W) and one (B, F, 2 W) = {want}, got {got}")
        offs = list(mod_offsets) if mod_offsets is not None else [None] * (self.depth + 1)
        fast = self.fast_inference and not torch.is_grad_enabled()
        biases = self._cached_attn_biases(B, N, attn_mask, key_bias, key_bias_scale, x.dtype, x.device, fast)
        attns = []
        for block, bias, off in zip(self.blocks, biases, offs):
            x, attn = block(x, c, text, bias, return_attn, off, fast=fast)       # (B, F, T, W)
            attns.append(attn)
        hidden = x                                                                # (B, F, T, W)
        velocity = self.unpatchify(self.final_layer(hidden, c, offs[-1]))         # (B, F, C, h, w)
        if return_attn:
            return velocity, hidden, attns                                        # [(B, H, N, N)] * depth
        return velocity, hidden


# --- backbone pretraining: a video world model --------------------------------------------

PRETRAIN_FRAME_TYPES = (L.OBS_RGB,) + (L.VIDEO,) * L.N_VIDEO


def video_pretrain_loss(backbone: VideoBackbone, latents: torch.Tensor, text: torch.Tensor,
                        flow: RectifiedFlow, generator: torch.Generator | None = None):
    """Future-frame prediction by rectified flow.

    latents (B, 1 + 3, C, h, w): VAE latents of a 13-frame clip (conditioning + 3 future);
    text (B, L, text_dim).  Frame 0 stays clean (tau 0, type OBS_RGB); frames 1..3 (type VIDEO)
    are noised with one tau per sample.  Returns ``(loss, metrics)`` with loss the velocity MSE
    on the future frames.
    """
    B, F = latents.shape[:2]
    if F != len(PRETRAIN_FRAME_TYPES):
        raise ValueError(f"video_pretrain_loss expects {len(PRETRAIN_FRAME_TYPES)} latent frames, got {F}")
    x0 = latents[:, 1:]                                                           # (B, 3, C, h, w)
    noise = torch.randn(x0.shape, generator=generator, dtype=x0.dtype, device=x0.device)
    tau = flow.sample_tau(B, generator=generator, device=latents.device).to(x0.dtype)  # (B,)
    x_tau = flow.add_noise(x0, noise, tau)
    frames = torch.cat([latents[:, :1], x_tau], dim=1)                            # (B, 4, C, h, w)
    tau_f = torch.cat([torch.zeros(B, 1, dtype=tau.dtype, device=tau.device),
                       tau[:, None].expand(B, F - 1)], dim=1)                     # (B, 4)
    ft = torch.tensor(PRETRAIN_FRAME_TYPES, dtype=torch.long, device=latents.device)
    v, _ = backbone(frames, tau_f, ft, text)
    loss = Fn.mse_loss(v[:, 1:], flow.target(x0, noise))
    return loss, {"loss": loss.detach().item(), "tau_mean": tau.mean().item()}


def perturb_zero_init(model: DiT, generator: torch.Generator | None = None, std: float = 0.05) -> DiT:
    """Give the adaLN-Zero and final-layer weights small random values, as after training, so an
    untrained DiT is not the zero map (tests, benchmarks).  In place; returns ``model``."""
    layers = [b.adaLN_modulation[-1] for b in model.blocks] + [model.final_layer.adaLN_modulation[-1],
                                                               model.final_layer.linear]
    with torch.no_grad():
        for m in layers:
            m.weight.copy_(torch.randn(m.weight.shape, generator=generator) * std)
            m.bias.copy_(torch.randn(m.bias.shape, generator=generator) * std)
    return model
