"""Heterogeneous Haptic Tokenization (paper, HHT; Eq. hht-mech): observations -> latent frames.

Every encoder returns latent frames ``(B, 16, 8, 8)`` for the observation group of the
sequence (see ``layout.py``):

* :class:`GelFusion` -- the two fingertips' frozen-VAE gel latents ``(B, 2, 16, 8, 8)`` fused by
  a learned pointwise (1x1) conv over the 32 concatenated channels (initialised to the mean of
  the two fingers, so the fused frame starts on the VAE's latent distribution).
* :class:`MechanicsEncoder` -- conv encoder E_X over each finger's 8 mechanical channels at
  36x48 -> 8x8, contact-state FiLM ``z = (1 + γ(κ)) ⊙ E_X(X) + β(κ)`` with γ, β from an MLP of
  κ (NaN CoP -> 0 plus a "CoP defined" indicator; last layer zero-initialised), the two
  fingers' encodings fused into one frame by a 1x1 conv.
* :class:`WrenchEncoder` -- causal dilated temporal conv E_w over the (32, 6) wrench history;
  returns the per-tick features and their mean (the pooled vector ACC consumes).
* :class:`ProprioEncoder` -- MLP(robot state) + E_w pooled + MLP(previous executed chunk)
  -> the proprio frame.

Inputs are normalised by the constants of :class:`HHTNorm` (saved in checkpoints).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Mapping, NamedTuple

import torch
import torch.nn as nn
import torch.nn.functional as F

from hapticwam.data import schema
from hapticwam.models.layout import LATENT_C, LATENT_H, LATENT_W

FRAME_NUMEL = LATENT_C * LATENT_H * LATENT_W
KAPPA_IN = schema.N_CONTACT_STATE + 1          # κ with NaN CoP -> 0, plus the indicator


@dataclass(frozen=True)
class HHTNorm:
    """Input normalisation: ``x_norm = (x - offset) / scale`` (scales > 0)."""
    # mechanical channels (deform_x, deform_y, depth, shear_x, shear_y, force_x, force_y, force_z)
    mech_scale: tuple[float, ...] = (0.5, 0.5, 0.5, 0.05, 0.05, 0.02, 0.02, 0.05)
    # contact state (fx fy fz N, tx ty tz N m, area m^2, cop_x cop_y m, slip, mask_frac)
    state_scale: tuple[float, ...] = (5.0, 5.0, 20.0, 0.1, 0.1, 0.1, 2e-4, 0.018, 0.0135, 1.0, 1.0)
    wrench_scale: tuple[float, ...] = (10.0, 10.0, 10.0, 1.0, 1.0, 1.0)
    # robot state (ee_pos 3, ee_rot6d 6, gripper 1, q 6)
    robot_offset: tuple[float, ...] = (0.0, 0.0, 0.2) + (0.0,) * 6 + (0.0425,) + (0.0,) * 6
    robot_scale: tuple[float, ...] = (0.3, 0.3, 0.3) + (1.0,) * 6 + (0.0425,) + (math.pi,) * 6
    # action rows (dpos m, drotvec rad, gripper m)
    action_offset: tuple[float, ...] = (0.0,) * 6 + (0.0425,)
    action_scale: tuple[float, ...] = (0.01,) * 3 + (0.03,) * 3 + (0.0425,)

    def __post_init__(self):
        sizes = {"mech_scale": schema.N_MECH, "state_scale": schema.N_CONTACT_STATE,
                 "wrench_scale": schema.WRENCH_DIM, "robot_offset": schema.ROBOT_STATE_DIM,
                 "robot_scale": schema.ROBOT_STATE_DIM, "action_offset": schema.ACTION_DIM,
                 "action_scale": schema.ACTION_DIM}
        for name, n in sizes.items():
            v = getattr(self, name)
            if len(v) != n:
                raise ValueError(f"HHTNorm.{name} must have {n} values, got {len(v)}")
            if name.endswith("scale") and not all(x > 0 for x in v):
                raise ValueError(f"HHTNorm.{name} must be > 0, got {v}")

    def to_dict(self) -> dict:
        return {k: list(v) for k, v in dataclasses.asdict(self).items()}

    @staticmethod
    def from_dict(d: Mapping) -> "HHTNorm":
        names = {f.name for f in dataclasses.fields(HHTNorm)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"HHTNorm.from_dict: unknown keys {unknown}")
        return HHTNorm(**{k: tuple(float(x) for x in v) for k, v in d.items()})

    @staticmethod
    def fit(batch: Mapping[str, torch.Tensor], floors: Mapping[str, tuple[float, ...]] | None = None) -> "HHTNorm":
        """Statistics from a batch of windows: per-channel std for the scales (mean for the
        robot/action offsets); tactile entries only where ``has_tactile``.

        Every scale is floored (:data:`SCALE_FLOORS`, in the input's physical unit): a channel
        that is constant in the demonstrations (a tool-rotation term, an unused rotation delta)
        would otherwise get a scale of ~1e-6, and the first 1e-4 rad the policy's own rows add
        in closed loop would reach the network as a ~100-sigma input."""
        fl = {**SCALE_FLOORS, **(floors or {})}
        b = {k: torch.nan_to_num(torch.as_tensor(v).double()) for k, v in batch.items()}
        keep = (b["has_tactile"].reshape(-1) > 0 if "has_tactile" in b
                else torch.ones(b["robot_state"].shape[0], dtype=torch.bool))

        def std(x, dims, name):
            f = torch.as_tensor(fl[name], dtype=torch.float64)
            return tuple(float(s) for s in torch.maximum(x.std(dims), f))

        mean = lambda x, dims: tuple(float(s) for s in x.mean(dims))              # noqa: E731
        out = {"wrench_scale": std(b["wrench_hist"], (0, 1), "wrench_scale"),
               "robot_offset": mean(b["robot_state"], 0), "robot_scale": std(b["robot_state"], 0, "robot_scale"),
               "action_offset": mean(b["prev_chunk"], (0, 1)),
               "action_scale": std(b["prev_chunk"], (0, 1), "action_scale")}
        if "fields" in b and int(keep.sum()) > 1:
            out["mech_scale"] = std(b["fields"][keep], (0, 1, 3, 4), "mech_scale")
            out["state_scale"] = std(b["contact_state"][keep], (0, 1), "state_scale")
        return dataclasses.replace(HHTNorm(), **out)


# Floors of HHTNorm.fit's scales, per channel in physical units (m, rad, N, N m, m^2, mm)
SCALE_FLOORS = {
    "robot_scale": (0.01,) * 3 + (0.05,) * 6 + (0.002,) + (0.02,) * 6,
    "action_scale": (1e-3,) * 3 + (1e-2,) * 3 + (1e-3,),
    "wrench_scale": (0.1,) * 3 + (0.01,) * 3,
    "state_scale": (0.1,) * 3 + (1e-3,) * 3 + (1e-6, 1e-3, 1e-3, 0.01, 0.01),
    "mech_scale": (1e-3,) * 8,
}


def _buf(x: tuple[float, ...]) -> torch.Tensor:
    return torch.tensor(x, dtype=torch.float32)


def mlp(d_in: int, d_hidden: int, d_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_in, d_hidden), nn.GELU(), nn.Linear(d_hidden, d_out))


class GelFusion(nn.Module):
    """``(B, 2, 16, 8, 8)`` gel latents -> ``(B, 16, 8, 8)`` by a 1x1 conv over 32 channels."""

    def __init__(self):
        super().__init__()
        self.proj = nn.Conv2d(2 * LATENT_C, LATENT_C, kernel_size=1)
        with torch.no_grad():
            eye = torch.eye(LATENT_C)[:, :, None, None] * 0.5
            self.proj.weight.copy_(torch.cat([eye, eye], 1))
            self.proj.bias.zero_()

    def forward(self, gel_latents: torch.Tensor) -> torch.Tensor:
        B = gel_latents.shape[0]
        return self.proj(gel_latents.reshape(B, 2 * LATENT_C, LATENT_H, LATENT_W))  # (B, 16, 8, 8)


class MechanicsEncoder(nn.Module):
    """Mechanical fields ``(B, 2, 8, 36, 48)`` + contact state ``(B, 2, 11)`` -> ``(B, 16, 8, 8)``."""

    def __init__(self, norm: HHTNorm | None = None, width: int = 64, film_hidden: int = 64):
        super().__init__()
        norm = norm or HHTNorm()
        self.register_buffer("mech_scale", _buf(norm.mech_scale), persistent=False)
        self.register_buffer("state_scale", _buf(norm.state_scale), persistent=False)
        w = width
        # E_X: 36x48 -> 18x24 -> 9x12 -> 8x8 (kernel (2, 5), no padding)
        self.enc = nn.Sequential(
            nn.Conv2d(schema.N_MECH, w // 2, 3, padding=1), nn.GELU(),
            nn.Conv2d(w // 2, w, 3, stride=2, padding=1), nn.GELU(),
            nn.Conv2d(w, w, 3, stride=2, padding=1), nn.GELU(),
            nn.Conv2d(w, w, (2, 5)), nn.GELU(),
            nn.Conv2d(w, LATENT_C, 1))
        self.film = mlp(KAPPA_IN, film_hidden, 2 * LATENT_C)     # -> (γ, β) per channel
        nn.init.zeros_(self.film[-1].weight)
        nn.init.zeros_(self.film[-1].bias)
        self.fuse = nn.Conv2d(2 * LATENT_C, LATENT_C, 1)

    def kappa_features(self, kappa: torch.Tensor) -> torch.Tensor:
        """``(..., 11)`` with NaN CoP -> ``(..., 12)``: normalised, NaN -> 0, + CoP-defined flag."""
        defined = torch.isfinite(kappa[..., list(schema.COP_COLUMNS)]).all(-1, keepdim=True)
        k = torch.nan_to_num(kappa.float() / self.state_scale, nan=0.0)
        k = torch.where(defined, k, k.index_fill(-1, torch.tensor(schema.COP_COLUMNS, device=k.device), 0.0))
        return torch.cat([k, defined.float()], -1)

    def encode_x(self, fields: torch.Tensor) -> torch.Tensor:
        """E_X per finger: ``(B, 2, 8, H, W) -> (B, 2, 16, 8, 8)``."""
        B, nf = fields.shape[:2]
        x = torch.nan_to_num(fields.float()) / self.mech_scale[:, None, None]
        return self.enc(x.flatten(0, 1)).reshape(B, nf, LATENT_C, LATENT_H, LATENT_W)

    def encode_fingers(self, fields: torch.Tensor, kappa: torch.Tensor) -> torch.Tensor:
        """FiLM-modulated per-finger encodings ``(B, 2, 16, 8, 8)`` (Eq. hht-mech)."""
        ex = self.encode_x(fields)                                             # (B, 2, 16, 8, 8)
        gamma, beta = self.film(self.kappa_features(kappa)).chunk(2, -1)       # (B, 2, 16) each
        return (1 + gamma[..., None, None]) * ex + beta[..., None, None]

    def forward(self, fields: torch.Tensor, kappa: torch.Tensor) -> torch.Tensor:
        z = self.encode_fingers(fields, kappa)                                 # (B, 2, 16, 8, 8)
        return self.fuse(z.flatten(1, 2))                                      # (B, 16, 8, 8)


class WrenchEncoder(nn.Module):
    """Causal dilated temporal conv E_w: ``(B, K, 6)`` -> features ``(B, K, dim)``, pooled ``(B, dim)``.

    Output at tick t depends on ticks <= t only (left padding); receptive field
    ``1 + (kernel - 1) * sum(dilations)`` = 31 ticks by default.
    """

    def __init__(self, norm: HHTNorm | None = None, dim: int = 64, kernel: int = 3,
                 dilations: tuple[int, ...] = (1, 2, 4, 8)):
        super().__init__()
        norm = norm or HHTNorm()
        self.register_buffer("scale", _buf(norm.wrench_scale), persistent=False)
        self.kernel, self.dilations, self.dim = kernel, dilations, dim
        self.inp = nn.Conv1d(schema.WRENCH_DIM, dim, 1)
        self.convs = nn.ModuleList(nn.Conv1d(dim, dim, kernel, dilation=d) for d in dilations)

    def forward(self, wrench_hist: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = self.inp((torch.nan_to_num(wrench_hist.float()) / self.scale).transpose(1, 2))  # (B, dim, K)
        for conv, d in zip(self.convs, self.dilations):
            x = x + F.gelu(conv(F.pad(x, ((self.kernel - 1) * d, 0))))        # causal, (B, dim, K)
        feats = x.transpose(1, 2)                                              # (B, K, dim)
        return feats, feats.mean(1)                                            # (B, K, dim), (B, dim)


class ProprioEncoder(nn.Module):
    """Robot state ``(B, 16)``, wrench history ``(B, 32, 6)``, previous executed chunk ``(B, 16, 7)``
    -> proprio frame ``(B, 16, 8, 8)`` and the pooled wrench vector ``(B, wrench_dim)``.

    ``extra_dim > 0`` adds one more standardised input vector ``(B, extra_dim)`` (the object
    locator's features, :mod:`hapticwam.models.locator`) through its own MLP."""

    def __init__(self, norm: HHTNorm | None = None, hidden: int = 128, wrench_dim: int = 64,
                 chunk_len: int = 16, extra_dim: int = 0):
        super().__init__()
        norm = norm or HHTNorm()
        self.register_buffer("robot_offset", _buf(norm.robot_offset), persistent=False)
        self.register_buffer("robot_scale", _buf(norm.robot_scale), persistent=False)
        self.register_buffer("action_offset", _buf(norm.action_offset), persistent=False)
        self.register_buffer("action_scale", _buf(norm.action_scale), persistent=False)
        self.wrench = WrenchEncoder(norm, dim=wrench_dim)
        self.state_mlp = mlp(schema.ROBOT_STATE_DIM, hidden, hidden)
        self.chunk_mlp = mlp(chunk_len * schema.ACTION_DIM, hidden, hidden)
        self.extra_dim = int(extra_dim)
        self.extra_mlp = mlp(self.extra_dim, hidden, hidden) if self.extra_dim else None
        self.out = nn.Sequential(nn.GELU(), nn.Linear((3 if self.extra_dim else 2) * hidden + wrench_dim, FRAME_NUMEL))

    def normalize_chunk(self, chunk: torch.Tensor) -> torch.Tensor:
        """``(B, n, 7) -> (B, n * 7)`` normalised actions."""
        return ((chunk.float() - self.action_offset) / self.action_scale).flatten(1)

    def forward(self, robot_state: torch.Tensor, wrench_hist: torch.Tensor,
                prev_chunk: torch.Tensor, extra: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        s = self.state_mlp((robot_state.float() - self.robot_offset) / self.robot_scale)  # (B, hidden)
        _, w = self.wrench(wrench_hist)                                        # (B, wrench_dim)
        a = self.chunk_mlp(self.normalize_chunk(prev_chunk))                   # (B, hidden)
        parts = [s, w, a]
        if self.extra_mlp is not None:
            if extra is None or extra.shape[-1] != self.extra_dim:
                raise ValueError(f"ProprioEncoder(extra_dim={self.extra_dim}) needs extra (B, {self.extra_dim}), "
                                 f"got {None if extra is None else tuple(extra.shape)}")
            parts.append(self.extra_mlp(extra.float()))                        # (B, hidden)
        frame = self.out(torch.cat(parts, -1)).reshape(-1, LATENT_C, LATENT_H, LATENT_W)
        return frame, w                                                        # (B,16,8,8), (B,wd)


class HHTOutput(NamedTuple):
    rgb0: torch.Tensor            # (B, 16, 8, 8) passed through
    gel: torch.Tensor | None      # (B, 16, 8, 8), teacher only
    mech: torch.Tensor | None     # (B, 16, 8, 8), teacher only
    proprio: torch.Tensor         # (B, 16, 8, 8)
    wrench_vec: torch.Tensor      # (B, wrench_dim) pooled E_w, for ACC

    def obs_frames(self) -> torch.Tensor:
        """Observation group in layout order: teacher ``(B, 4, 16, 8, 8)`` [rgb0, gel, mech,
        proprio], student ``(B, 2, 16, 8, 8)`` [rgb0, proprio]."""
        frames = [self.rgb0] + ([self.gel, self.mech] if self.gel is not None else []) + [self.proprio]
        return torch.stack(frames, 1)


class HapticTokenizer(nn.Module):
    """All HHT encoders; ``tactile=False`` (student) has no gel or mechanics encoders."""

    def __init__(self, norm: HHTNorm | None = None, tactile: bool = True, hidden: int = 128,
                 wrench_dim: int = 64, mech_width: int = 64, extra_dim: int = 0):
        super().__init__()
        self.norm = norm or HHTNorm()
        self.tactile = tactile
        self.gel = GelFusion() if tactile else None
        self.mech = MechanicsEncoder(self.norm, width=mech_width) if tactile else None
        self.proprio = ProprioEncoder(self.norm, hidden=hidden, wrench_dim=wrench_dim, extra_dim=extra_dim)

    def forward(self, rgb0_latent: torch.Tensor, robot_state: torch.Tensor, wrench_hist: torch.Tensor,
                prev_chunk: torch.Tensor, gel_latents: torch.Tensor | None = None,
                fields: torch.Tensor | None = None, contact_state: torch.Tensor | None = None,
                extra: torch.Tensor | None = None) -> HHTOutput:
        proprio, wvec = self.proprio(robot_state, wrench_hist, prev_chunk, extra)
        if not self.tactile:
            return HHTOutput(rgb0_latent, None, None, proprio, wvec)
        if gel_latents is None or fields is None or contact_state is None:
            raise ValueError("HapticTokenizer(tactile=True) needs gel_latents, fields and contact_state")
        return HHTOutput(rgb0_latent, self.gel(gel_latents), self.mech(fields, contact_state), proprio, wvec)
