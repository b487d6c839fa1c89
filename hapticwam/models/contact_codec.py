"""Deterministic codec between contact packages / action chunks and latent frames.

The contact package, paper Eq. (8, cpk), of each future step j = 1..3 is packed into one latent
frame ``(16, 8, 8)``; a package of three steps becomes ``(B, 3, 16, 8, 8)``.  Values are
divided by the physical scales of :class:`CodecScales` so that packed values are roughly in
``[-1, 1]``.  The channel map and the action frames are :class:`ContactCodec`'s.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Iterable, Mapping

import torch
import torch.nn.functional as F

from hapticwam.data import schema
from hapticwam.models.layout import ACTIONS_PER_FRAME, LATENT_C, LATENT_H, LATENT_W, N_ACTION

N_STEPS = 3
GRID = (LATENT_H, LATENT_W)
PAD_SIZE = schema.PAD_SIZE                     # (x length 0.036 m, y width 0.027 m)
BAND_CELLS = 12                                # cells per event class in channel 12
GROUPS = ("displacement", "normal_force", "mask", "cop", "slip", "tip_wrench", "arm_wrench")
N_GROUPS = len(GROUPS)
GROUP_CHANNELS = {"displacement": (0, 1, 2, 3), "normal_force": (4, 5), "mask": (6, 7),
                  "cop": (8, 9), "slip": (10, 11), "tip_wrench": (13, 14), "arm_wrench": (15,)}
CH_DD, CH_DFZ, CH_MASK, CH_COP, CH_SLIP, CH_EVENT, CH_TIP, CH_ARM = 0, 4, 6, 8, 10, 12, 13, 15
PACKAGE_KEYS = ("c_event", "c_dD", "c_dFz", "c_mask", "c_cop", "c_slip", "c_wrench", "c_arm_wrench")
# summary of one packed step: event band means 5, channel means of 0..7 (8), CoP peaks 2,
# slip 2, fingertip wrenches 12, arm wrench 6 -- all in packed units
SUMMARY_DIM = schema.N_EVENTS + 8 + 2 + 2 + 12 + 6


def _pow2(x: float) -> float:
    """Nearest power of two (in log2) to ``x > 0``."""
    return float(2.0 ** round(math.log2(x)))


@dataclass(frozen=True)
class CodecScales:
    """Physical scales (packed value = physical value / scale) and the CoP bump geometry.

    Saved in checkpoints via :meth:`to_dict`.  Action scales must be powers of two (bit-exact
    round trip); :meth:`fit` rounds every scale to a power of two.
    """
    deform_mm: float = 0.5           # ΔD (mm)
    force_z_n: float = 2.0 ** -5     # ΔF^z per taxel (N), after area averaging
    tip_force_n: float = 16.0        # fingertip resultant force (N)
    tip_torque_nm: float = 0.25      # fingertip resultant torque (N m)
    arm_force_n: float = 16.0        # arm-side force (N)
    arm_torque_nm: float = 2.0       # arm-side torque (N m)
    action_pos_m: float = 2.0 ** -6  # dpos per 0.1 s (m)
    action_rot_rad: float = 2.0 ** -5  # drotvec per 0.1 s (rad)
    action_grip_m: float = 2.0 ** -4   # absolute gripper aperture (m)
    cop_sigma_cells: float = 1.0     # Gaussian bump standard deviation (latent cells)
    cop_threshold: float = 0.5       # bump peak below which the CoP is undefined

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"CodecScales.{f.name} must be a finite number > 0, got {v!r}")
        for name in ("action_pos_m", "action_rot_rad", "action_grip_m"):
            v = getattr(self, name)
            if _pow2(v) != v:
                raise ValueError(f"CodecScales.{name} must be a power of two, got {v!r}")
        if not self.cop_threshold < 1.0:
            raise ValueError(f"CodecScales.cop_threshold must be < 1, got {self.cop_threshold!r}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @staticmethod
    def from_dict(d: Mapping) -> "CodecScales":
        names = {f.name for f in dataclasses.fields(CodecScales)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"CodecScales.from_dict: unknown keys {unknown}")
        return CodecScales(**{k: float(v) for k, v in d.items()})

    @staticmethod
    def fit(windows: Mapping[str, torch.Tensor] | Iterable[Mapping[str, torch.Tensor]],
            quantile: float = 0.99, action_residual: bool = False,
            action_repr: str | None = None) -> "CodecScales":
        """Scales from data: the ``quantile`` of |value| per group (fields after area resizing,
        tactile targets only where ``has_tactile``), rounded to a power of two.

        ``action_residual``: the action frames carry the chunk minus the last executed action
        (``prev_chunk[:, -1]``, see :class:`~hapticwam.models.wam.HapticWAM`); the action scales
        are then the root mean square of those residuals, so that the action frames have about
        the unit variance of the flow's noise (a 99 % quantile of the absolute actions leaves
        the residuals at ~0.1-0.2 of the noise, below what a short run resolves).

        ``action_repr`` (:data:`ACTION_REPRS`; overrides ``action_residual``): scales of the
        rows as :func:`encode_action_rows` packs them, by root mean square as above.

        ``windows`` is a batch (dict of tensors with a leading B) or an iterable of windows or
        batches.  A group whose values are all zero keeps its default.
        """
        if action_repr is None:
            action_repr = "residual" if action_residual else None
        batches = [windows] if isinstance(windows, Mapping) else list(windows)
        if not batches:
            raise ValueError("CodecScales.fit needs at least one window")
        cat = {}
        for b in batches:
            b = {k: torch.as_tensor(v) for k, v in b.items()}
            if b["actions"].ndim == 2:                     # a single window: add B
                b = {k: v[None] for k, v in b.items()}
            keep = b["has_tactile"].reshape(-1) > 0 if "has_tactile" in b else None
            if action_repr is not None and "prev_chunk" not in b:
                raise ValueError(f"CodecScales.fit(action_repr={action_repr!r}) needs 'prev_chunk' in the windows")
            for k in ("c_dD", "c_dFz", "c_wrench", "c_arm_wrench", "actions"):
                v = torch.nan_to_num(b[k].double())
                if k == "actions" and action_repr is not None:
                    v = encode_action_rows(v, torch.nan_to_num(b["prev_chunk"].double()), action_repr)
                if k in ("c_dD", "c_dFz", "c_wrench") and keep is not None:
                    v = v[keep]
                if k in ("c_dD", "c_dFz"):
                    v = _area_resize(v, GRID)
                cat.setdefault(k, []).append(v)
        cat = {k: torch.cat(v) for k, v in cat.items()}
        default = CodecScales()

        def q(x: torch.Tensor, name: str) -> float:
            x = x.abs().reshape(-1)
            if x.numel() == 0:
                return getattr(default, name)
            k = min(max(1, math.ceil(quantile * x.numel())), x.numel())
            v = float(torch.kthvalue(x, k).values)          # no size limit, unlike quantile
            v = v if v > 0 else float(x.max())
            return _pow2(v) if v > 0 else getattr(default, name)

        def rms(x: torch.Tensor, name: str) -> float:
            v = float(x.pow(2).mean().sqrt()) if x.numel() else 0.0
            return _pow2(v) if v > 0 else getattr(default, name)

        qa = rms if action_repr is not None else q

        return dataclasses.replace(
            default,
            deform_mm=q(cat["c_dD"], "deform_mm"), force_z_n=q(cat["c_dFz"], "force_z_n"),
            tip_force_n=q(cat["c_wrench"][..., :3], "tip_force_n"),
            tip_torque_nm=q(cat["c_wrench"][..., 3:], "tip_torque_nm"),
            arm_force_n=q(cat["c_arm_wrench"][..., :3], "arm_force_n"),
            arm_torque_nm=q(cat["c_arm_wrench"][..., 3:], "arm_torque_nm"),
            action_pos_m=qa(cat["actions"][..., :3], "action_pos_m"),
            action_rot_rad=qa(cat["actions"][..., 3:6], "action_rot_rad"),
            action_grip_m=qa(cat["actions"][..., 6], "action_grip_m"))


ACTION_REPRS = ("residual", "delta", "target")


def encode_action_rows(actions: torch.Tensor, prev_chunk: torch.Tensor, repr_: str) -> torch.Tensor:
    """``(B, 16, 7)`` env rows -> what the action frames carry (``prev_chunk (B, 16, 7)``, the
    rows executed before the anchor):

    * ``"residual"`` -- each row minus the last executed row (the workbench's first choice; it
      rewards copying the previous chunk: "stay where you are" is its fixed point);
    * ``"delta"`` -- the rows themselves (per-step pose deltas, absolute aperture);
    * ``"target"`` -- UMI-like: position and summed rotation of each row's pose target relative
      to the current commanded pose (cumulative sums of the deltas), aperture relative to the
      last commanded aperture.
    """
    if repr_ == "residual":
        return actions - prev_chunk[:, -1:]
    if repr_ == "delta":
        return actions
    if repr_ == "target":
        out = actions.clone()
        out[..., :6] = torch.cumsum(actions[..., :6], dim=1)
        out[..., 6] = actions[..., 6] - prev_chunk[:, -1:, 6]
        return out
    raise ValueError(f"action representation must be one of {ACTION_REPRS}, got {repr_!r}")


def decode_action_rows(rep: torch.Tensor, prev_chunk: torch.Tensor, repr_: str) -> torch.Tensor:
    """Inverse of :func:`encode_action_rows`."""
    if repr_ == "residual":
        return rep + prev_chunk[:, -1:]
    if repr_ == "delta":
        return rep
    if repr_ == "target":
        out = rep.clone()
        out[:, 1:, :6] = rep[:, 1:, :6] - rep[:, :-1, :6]
        out[..., 6] = rep[..., 6] + prev_chunk[:, -1:, 6]
        return out
    raise ValueError(f"action representation must be one of {ACTION_REPRS}, got {repr_!r}")


def area_matrix(n_in: int, n_out: int, dtype=torch.float32, device=None) -> torch.Tensor:
    """``(n_out, n_in)`` exact area-averaging weights (fractional overlaps; rows sum to 1)."""
    edges = torch.arange(n_out + 1, dtype=torch.float64) * (n_in / n_out)     # (n_out + 1,)
    lo, hi = edges[:-1, None], edges[1:, None]                                # (n_out, 1)
    j = torch.arange(n_in, dtype=torch.float64)[None, :]                      # (1, n_in)
    overlap = (torch.minimum(hi, j + 1) - torch.maximum(lo, j)).clamp(min=0)  # (n_out, n_in)
    return (overlap / (n_in / n_out)).to(dtype=dtype, device=device)


def _area_resize(x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """``(..., H, W) -> (..., h, w)`` by exact area averaging."""
    rh = area_matrix(x.shape[-2], size[0], x.dtype, x.device)                  # (h, H)
    rw = area_matrix(x.shape[-1], size[1], x.dtype, x.device)                  # (w, W)
    return torch.einsum("ih,...hw,jw->...ij", rh, x, rw)


def _const_mean(v: torch.Tensor) -> torch.Tensor:
    """Mean over the last axis, bit-exact when all values are equal: ``v0 + mean(v - v0)``."""
    v0 = v[..., :1]
    return v0[..., 0] + (v - v0).mean(-1)


def _wrench_blocks() -> torch.Tensor:
    """``(6, 8, 8)`` bool: the cells of wrench component i."""
    m = torch.zeros(6, *GRID, dtype=torch.bool)
    for i in range(6):
        r, c = 2 * (i // 2), 4 * (i % 2)
        m[i, r:r + 2, c:c + 4] = True
    return m


def _action_quadrants() -> torch.Tensor:
    """``(4, 8, 8)`` bool: the cells of time step k within an action frame."""
    m = torch.zeros(ACTIONS_PER_FRAME, *GRID, dtype=torch.bool)
    for k in range(ACTIONS_PER_FRAME):
        r, c = 4 * (k // 2), 4 * (k % 2)
        m[k, r:r + 4, c:c + 4] = True
    return m


def group_masks() -> dict[str, torch.Tensor]:
    """Per loss group (in :data:`GROUPS` order) a bool mask ``(16, 8, 8)`` over a packed frame."""
    out = {}
    for g in GROUPS:
        m = torch.zeros(LATENT_C, *GRID, dtype=torch.bool)
        m[list(GROUP_CHANNELS[g])] = True
        out[g] = m
    return out


def event_band_mask() -> torch.Tensor:
    """``(16, 8, 8)`` bool: the event channel (all 64 cells; 60..63 carry target 0)."""
    m = torch.zeros(LATENT_C, *GRID, dtype=torch.bool)
    m[CH_EVENT] = True
    return m


def split_groups(frames: torch.Tensor) -> list[torch.Tensor]:
    """``(B, J, 16, 8, 8)`` -> seven tensors ``(B, J, n_m)``, one per group of :data:`GROUPS`."""
    flat = frames.flatten(-3)                                                  # (B, J, 1024)
    return [flat[..., m.flatten().to(frames.device)] for m in group_masks().values()]


class ContactCodec:
    """Packs contact packages and action chunks into latent frames and back (no parameters).

    Contact-frame channel map (rows ``r`` = pad y, 27 mm; columns ``c`` = pad x, 36 mm)
    -------------------------------------------------------------------------------------
    =========  =====================================================================  =========
    channel    content                                                                group
    =========  =====================================================================  =========
    0, 1       finger 0 ΔD (deform_x, deform_y), area-resized 36x48 -> 8x8, / deform   displacement
    2, 3       finger 1 ΔD (deform_x, deform_y)                                        displacement
    4, 5       finger 0, 1 ΔF^z, area-resized, / force_z                               normal_force
    6, 7       finger 0, 1 contact mask, area-resized (fraction of taxels in [0, 1])   mask
    8, 9       finger 0, 1 CoP: Gaussian bump exp(-d^2 / 2 s^2), s = cop_sigma_cells,  cop
               centred at the CoP's grid coordinate; all zero when the CoP is NaN
    10, 11     finger 0, 1 slip score, tiled (constant over the 8x8 grid)              slip
    12         event: one-hot bands over the row-major cells; class e (none, onset,    (band)
               hold, slip, release) owns cells 12e .. 12e+11 (1 on the true class's
               band, 0 elsewhere); cells 60..63 are always 0
    13, 14     finger 0, 1 resultant wrench [fx fy fz tx ty tz]: component i fills    tip_wrench
               the 2x4 block rows 2(i//2)..+1, cols 4(i%2)..+3; rows 6, 7 are 0;
               forces / tip_force, torques / tip_torque
    15         arm-side wrench, same blocks, / arm_force and / arm_torque             arm_wrench
    =========  =====================================================================  =========

    The seven loss groups of paper Eq. (12, contact-loss) plus the event band partition the frame
    exactly (``group_masks()`` and ``event_band_mask()``); unused cells belong to their
    channel's group with target 0, so every packed value is supervised.

    CoP grid coordinates: column ``u = (x / 0.036 + 0.5) * 8 - 0.5`` and row
    ``v = (y / 0.027 + 0.5) * 8 - 0.5`` (cell centres at integers, pad centre at 3.5); CoPs are
    clamped to the pad before packing.  Unpacking fits a Gaussian of the known width to the
    3x3 neighbourhood of the peak (weighted least squares on log values, exact for a clean
    bump) and returns NaN when the peak is below ``cop_threshold``.

    Action frames: ``(B, 16, 7)`` -> ``(B, 4, 16, 8, 8)``, four time steps per frame.  Time step
    k of a frame fills quadrant k (0 top-left, 1 top-right, 2 bottom-left, 3 bottom-right, 4x4
    cells) of channels d and 8 + d for action dimension d (0..6); channels 7 and 15 are 0.
    Actions are divided by power-of-two scales, so the action round trip is bit-exact.

    Unpack reads block values as ``v0 + mean(v - v0)``: the mean for noisy predictions and
    bit-exact for a constant block.  Grid fields come back at 8x8 (compare them with the
    area-downsampled truth, :meth:`ContactCodec.to_grid`); :meth:`ContactCodec.upsample`
    returns them at 36x48.  NaN in non-CoP inputs (missing tactile streams) is packed as 0.
    """

    def __init__(self, scales: CodecScales | None = None):
        self.scales = scales or CodecScales()
        s = self.scales
        self._tip = torch.tensor([s.tip_force_n] * 3 + [s.tip_torque_nm] * 3)        # (6,)
        self._arm = torch.tensor([s.arm_force_n] * 3 + [s.arm_torque_nm] * 3)        # (6,)
        self._act = torch.tensor([s.action_pos_m] * 3 + [s.action_rot_rad] * 3 + [s.action_grip_m])
        self._wblocks = _wrench_blocks()                                              # (6, 8, 8)
        self._quads = _action_quadrants()                                             # (4, 8, 8)
        band = torch.zeros(schema.N_EVENTS, GRID[0] * GRID[1])
        for e in range(schema.N_EVENTS):
            band[e, BAND_CELLS * e:BAND_CELLS * (e + 1)] = 1.0
        self._band = band.reshape(schema.N_EVENTS, *GRID)                             # (5, 8, 8)

    # ---- grids -------------------------------------------------------------------------
    @staticmethod
    def to_grid(x: torch.Tensor) -> torch.Tensor:
        """``(..., H, W) -> (..., 8, 8)`` by exact area averaging (identity if already 8x8)."""
        return x if tuple(x.shape[-2:]) == GRID else _area_resize(x, GRID)

    @staticmethod
    def upsample(x: torch.Tensor, size: tuple[int, int] = (36, 48),
                 mode: str = "bilinear") -> torch.Tensor:
        """``(..., 8, 8) -> (..., H, W)`` by interpolation (``mode`` of ``F.interpolate``)."""
        lead = x.shape[:-2]
        y = x.reshape(-1, 1, *x.shape[-2:])
        kw = {"align_corners": False} if mode in ("bilinear", "bicubic") else {}
        return F.interpolate(y, size=size, mode=mode, **kw).reshape(*lead, *size)

    def _cells(self) -> tuple[torch.Tensor, torch.Tensor]:
        r = torch.arange(GRID[0], dtype=torch.float32)
        c = torch.arange(GRID[1], dtype=torch.float32)
        return torch.meshgrid(r, c, indexing="ij")                                   # (8, 8) each

    @staticmethod
    def cop_to_grid(cop: torch.Tensor) -> torch.Tensor:
        """``(..., 2)`` pad metres (x, y) -> ``(..., 2)`` grid (row v, column u)."""
        u = (cop[..., 0] / PAD_SIZE[0] + 0.5) * GRID[1] - 0.5
        v = (cop[..., 1] / PAD_SIZE[1] + 0.5) * GRID[0] - 0.5
        return torch.stack([v, u], -1)

    @staticmethod
    def grid_to_cop(rc: torch.Tensor) -> torch.Tensor:
        """``(..., 2)`` grid (row, column) -> ``(..., 2)`` pad metres (x, y)."""
        x = ((rc[..., 1] + 0.5) / GRID[1] - 0.5) * PAD_SIZE[0]
        y = ((rc[..., 0] + 0.5) / GRID[0] - 0.5) * PAD_SIZE[1]
        return torch.stack([x, y], -1)

    # ---- contact package -----------------------------------------------------------------
    def pack_events(self, event: torch.Tensor) -> torch.Tensor:
        """``(...,)`` int64 events -> ``(..., 8, 8)`` one-hot band channel."""
        return self._band.to(event.device)[event]

    def pack(self, package: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """Contact package (dict of ``c_*`` with a leading B; grids 36x48, any HxW or 8x8)
        -> ``(B, 3, 16, 8, 8)`` float32."""
        missing = [k for k in PACKAGE_KEYS if k not in package]
        if missing:
            raise ValueError(f"ContactCodec.pack: package lacks {missing}")
        s = self.scales
        ev = package["c_event"].long()                                         # (B, J)
        B, J = ev.shape
        dev = ev.device
        f = lambda k: torch.nan_to_num(package[k].float().to(dev))             # noqa: E731
        frames = torch.zeros(B, J, LATENT_C, *GRID, device=dev)
        frames[:, :, CH_DD:CH_DD + 4] = (self.to_grid(f("c_dD")) / s.deform_mm).reshape(B, J, 4, *GRID)
        frames[:, :, CH_DFZ:CH_DFZ + 2] = self.to_grid(f("c_dFz")) / s.force_z_n
        frames[:, :, CH_MASK:CH_MASK + 2] = self.to_grid(f("c_mask"))
        # CoP bumps: (B, J, 2, 2) -> (B, J, 2, 8, 8)
        cop = package["c_cop"].float().to(dev)
        defined = torch.isfinite(cop).all(-1)                                  # (B, J, 2)
        half = torch.tensor([PAD_SIZE[0] / 2, PAD_SIZE[1] / 2], device=dev)
        rc = self.cop_to_grid(torch.maximum(torch.minimum(torch.nan_to_num(cop), half), -half))
        rr, cc = (t.to(dev) for t in self._cells())
        d2 = (rr - rc[..., 0, None, None]) ** 2 + (cc - rc[..., 1, None, None]) ** 2
        bump = torch.exp(-d2 / (2 * s.cop_sigma_cells ** 2))                   # (B, J, 2, 8, 8)
        frames[:, :, CH_COP:CH_COP + 2] = bump * defined[..., None, None]
        frames[:, :, CH_SLIP:CH_SLIP + 2] = f("c_slip")[..., None, None].expand(B, J, 2, *GRID)
        frames[:, :, CH_EVENT] = self.pack_events(ev)
        blocks = self._wblocks.to(dev).float()                                 # (6, 8, 8)
        tip = f("c_wrench") / self._tip.to(dev)                                # (B, J, 2, 6)
        arm = f("c_arm_wrench") / self._arm.to(dev)                            # (B, J, 6)
        frames[:, :, CH_TIP:CH_TIP + 2] = torch.einsum("bjfi,ihw->bjfhw", tip, blocks)
        frames[:, :, CH_ARM] = torch.einsum("bji,ihw->bjhw", arm, blocks)
        return frames

    def _unpack_cop(self, ch: torch.Tensor) -> torch.Tensor:
        """``(N, 8, 8)`` bump channels -> ``(N, 2)`` pad metres, NaN where the peak is low."""
        s = self.scales
        N = ch.shape[0]
        peak, idx = ch.reshape(N, -1).max(-1)                                  # (N,)
        r0, c0 = idx // GRID[1], idx % GRID[1]
        padded = F.pad(ch, (1, 1, 1, 1))                                       # (N, 10, 10)
        d = torch.tensor([-1, 0, 1], device=ch.device)
        dr, dc = torch.meshgrid(d, d, indexing="ij")
        dr, dc = dr.reshape(-1), dc.reshape(-1)                                # (9,)
        vals = padded[torch.arange(N, device=ch.device)[:, None],
                      (r0[:, None] + 1 + dr), (c0[:, None] + 1 + dc)]          # (N, 9)
        w = torch.where(vals > 1e-3 * peak[:, None].clamp(min=1e-12), vals, torch.zeros_like(vals))
        two_s2 = 2 * s.cop_sigma_cells ** 2
        y = torch.log(vals.clamp(min=1e-12)) + (dr ** 2 + dc ** 2).float() / two_s2   # (N, 9)
        A = torch.stack([torch.ones_like(y), dr.float().expand_as(y), dc.float().expand_as(y)], -1)
        # float64: in float32 the 1e-8 ridge vanishes next to O(1) weights, and a noisy
        # (predicted) frame whose weighted cells are collinear would make M singular
        A, w, y = A.double(), w.double(), y.double()
        AtW = A.transpose(1, 2) * w[:, None, :]                                # (N, 3, 9)
        M = AtW @ A + 1e-8 * torch.eye(3, dtype=A.dtype, device=ch.device)     # (N, 3, 3)
        theta = torch.linalg.solve(M, (AtW @ y[..., None]))[..., 0].to(ch.dtype)   # (N, 3)
        delta = (theta[:, 1:] * s.cop_sigma_cells ** 2).clamp(-1.0, 1.0)       # (N, 2) rows, cols
        rc = torch.stack([r0, c0], -1).float() + delta
        rc = torch.stack([rc[:, 0].clamp(-0.5, GRID[0] - 0.5), rc[:, 1].clamp(-0.5, GRID[1] - 0.5)], -1)
        cop = self.grid_to_cop(rc)
        return torch.where((peak >= s.cop_threshold)[:, None], cop, torch.full_like(cop, float("nan")))

    def unpack(self, frames: torch.Tensor, size: tuple[int, int] | None = None) -> dict[str, torch.Tensor]:
        """``(B, J, 16, 8, 8)`` -> package dict.  Grid fields ``c_dD (B,J,2,2,h,w)``,
        ``c_dFz``/``c_mask (B,J,2,h,w)`` at 8x8, or upsampled to ``size`` (e.g. (36, 48)).
        Also ``c_event_scores (B,J,5)``: the mean of each event band.  Mask and slip are
        clamped to [0, 1]."""
        s = self.scales
        B, J = frames.shape[:2]
        dev = frames.device
        frames = frames.float()
        out = {}
        dD = frames[:, :, CH_DD:CH_DD + 4].reshape(B, J, 2, 2, *GRID) * s.deform_mm
        dFz = frames[:, :, CH_DFZ:CH_DFZ + 2] * s.force_z_n
        mask = frames[:, :, CH_MASK:CH_MASK + 2].clamp(0.0, 1.0)
        if size is not None:
            dD, dFz, mask = self.upsample(dD, size), self.upsample(dFz, size), self.upsample(mask, size)
        out["c_dD"], out["c_dFz"], out["c_mask"] = dD, dFz, mask
        band = self._band.to(dev).reshape(schema.N_EVENTS, -1).bool()          # (5, 64)
        ev_flat = frames[:, :, CH_EVENT].reshape(B, J, -1)                     # (B, J, 64)
        scores = torch.stack([ev_flat[..., band[e]].mean(-1) for e in range(schema.N_EVENTS)], -1)
        out["c_event_scores"] = scores                                         # (B, J, 5)
        out["c_event"] = scores.argmax(-1)                                     # (B, J)
        cop = self._unpack_cop(frames[:, :, CH_COP:CH_COP + 2].reshape(-1, *GRID))   # (B*J*2, 2)
        out["c_cop"] = cop.reshape(B, J, 2, 2)
        out["c_slip"] = _const_mean(frames[:, :, CH_SLIP:CH_SLIP + 2].flatten(-2)).clamp(0.0, 1.0)
        blocks = self._wblocks.to(dev).reshape(6, -1)                          # (6, 64)
        tip = frames[:, :, CH_TIP:CH_TIP + 2].flatten(-2)                      # (B, J, 2, 64)
        arm = frames[:, :, CH_ARM].flatten(-2)                                 # (B, J, 64)
        tip = torch.stack([_const_mean(tip[..., blocks[i]]) for i in range(6)], -1)  # (B, J, 2, 6)
        arm = torch.stack([_const_mean(arm[..., blocks[i]]) for i in range(6)], -1)  # (B, J, 6)
        out["c_wrench"], out["c_arm_wrench"] = tip * self._tip.to(dev), arm * self._arm.to(dev)
        return out

    def summarize(self, frames: torch.Tensor) -> torch.Tensor:
        """Packed-unit summary of packed steps ``(..., 16, 8, 8) -> (..., SUMMARY_DIM)``:
        event band means (5), means of channels 0..7 (8), CoP bump peaks (2), slip (2),
        fingertip wrenches (12), arm wrench (6).  Differentiable."""
        flat = frames.flatten(-2)                                              # (..., 16, 64)
        band = self._band.to(frames.device).reshape(schema.N_EVENTS, -1)       # (5, 64)
        ev = flat[..., CH_EVENT, :] @ band.T / BAND_CELLS                      # (..., 5)
        blocks = self._wblocks.to(frames.device).reshape(6, -1).float() / 8.0  # (6, 64)
        tip = (flat[..., CH_TIP:CH_TIP + 2, :] @ blocks.T).flatten(-2)         # (..., 12)
        arm = flat[..., CH_ARM, :] @ blocks.T                                  # (..., 6)
        return torch.cat([ev, flat[..., :8, :].mean(-1), flat[..., CH_COP:CH_COP + 2, :].amax(-1),
                          flat[..., CH_SLIP:CH_SLIP + 2, :].mean(-1), tip, arm], -1)

    # ---- actions ---------------------------------------------------------------------------
    def pack_actions(self, actions: torch.Tensor) -> torch.Tensor:
        """``(B, 16, 7)`` physical actions -> ``(B, 4, 16, 8, 8)``."""
        B, n, d = actions.shape
        if n != N_ACTION * ACTIONS_PER_FRAME or d != schema.ACTION_DIM:
            raise ValueError(f"pack_actions expects (B, {N_ACTION * ACTIONS_PER_FRAME}, "
                             f"{schema.ACTION_DIM}), got {tuple(actions.shape)}")
        a = (actions.float() / self._act.to(actions.device)).reshape(B, N_ACTION, ACTIONS_PER_FRAME, d)
        quads = self._quads.to(actions.device).float()                         # (4, 8, 8)
        grid = torch.einsum("bfkd,khw->bfdhw", a, quads)                       # (B, 4, 7, 8, 8)
        frames = torch.zeros(B, N_ACTION, LATENT_C, *GRID, device=actions.device)
        frames[:, :, :d] = grid
        frames[:, :, 8:8 + d] = grid
        return frames

    @staticmethod
    def action_channel_weights(grip_weight: float = 1.0) -> torch.Tensor:
        """``(LATENT_C,)`` loss weights of the action frames' channels: the gripper's two copies
        ``grip_weight``, every other channel (the pose's copies and the zero padding) 1, scaled
        to a mean of 1 (all ones for ``grip_weight`` 1)."""
        w = torch.ones(LATENT_C, dtype=torch.float64)
        g = schema.ACTION_DIM - 1
        w[g] = w[8 + g] = float(grip_weight)
        return (w / w.mean()).float()

    def unpack_actions(self, frames: torch.Tensor) -> torch.Tensor:
        """``(B, 4, 16, 8, 8) -> (B, 16, 7)`` physical actions (both copies averaged)."""
        B = frames.shape[0]
        d = schema.ACTION_DIM
        quads = self._quads.to(frames.device).reshape(ACTIONS_PER_FRAME, -1)   # (4, 64)
        f = frames.float().flatten(-2)                                         # (B, 4, 16, 64)
        both = torch.cat([f[:, :, :d], f[:, :, 8:8 + d]], -1)                  # (B, 4, 7, 128)
        quads2 = torch.cat([quads, quads], -1)                                 # (4, 128)
        vals = torch.stack([_const_mean(both[..., quads2[k]]) for k in range(ACTIONS_PER_FRAME)], 2)
        return vals.reshape(B, N_ACTION * ACTIONS_PER_FRAME, d) * self._act.to(frames.device)
