"""What the teacher reads and predicts, as figures: the HHT inputs, the frozen VAE on gel images
and the contact codec (paper, Heterogeneous Haptic Tokenization, Structured Contact Prediction).

Re-exported by :mod:`hapticwam.eval.inspect` (its docstring lists every figure and its axes).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, NamedTuple

import matplotlib.pyplot as plt
import numpy as np
import torch
import torch.nn.functional as F

from hapticwam.data import schema
from hapticwam.models.contact_codec import (CH_ARM, CH_COP, CH_EVENT, CH_TIP, GRID, PACKAGE_KEYS, PAD_SIZE,
                                            ContactCodec)
from hapticwam.models.layout import RGB_SIZE
from hapticwam.models.vae import psnr

UNITS = {"deform_x": "mm", "deform_y": "mm", "depth": "mm", "shear_x": "mm", "shear_y": "mm",
         "force_x": "N", "force_y": "N", "force_z": "N"}
SIGNED = {"deform_x", "deform_y", "shear_x", "shear_y", "force_x", "force_y"}


# --- small helpers ----------------------------------------------------------------------------

def _side_by_side(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Two ``(H, W)`` images with a NaN column between them: ``(H, 2W + 1)``."""
    gap = np.full((a.shape[0], 1), np.nan, np.float32)
    return np.concatenate([a, gap, b], axis=1).astype(np.float32)


def frame_mosaic(frame: np.ndarray, ncols: int = 4) -> np.ndarray:
    """A latent frame ``(C, h, w)`` as one image: channels row-major in ``ncols`` columns,
    one NaN row / column between them, ``(rows (h + 1) - 1, ncols (w + 1) - 1)``."""
    c, h, w = frame.shape
    rows = -(-c // ncols)
    out = np.full((rows * (h + 1) - 1, ncols * (w + 1) - 1), np.nan, np.float32)
    for i in range(c):
        r, k = divmod(i, ncols)
        out[r * (h + 1):r * (h + 1) + h, k * (w + 1):k * (w + 1) + w] = frame[i]
    return out


def _imshow(ax, img: np.ndarray, title: str, signed: bool = True, cmap: str | None = None):
    """``img`` with a symmetric (signed) or [0, max] colour range; the range goes in the title."""
    finite = np.isfinite(img)
    m = float(np.abs(img[finite]).max()) if finite.any() else 0.0
    m = m if m > 0 else 1.0
    cm = plt.get_cmap(cmap or ("coolwarm" if signed else "viridis")).with_extremes(bad="white")
    ax.imshow(img, cmap=cm, vmin=-m if signed else 0.0, vmax=m, interpolation="nearest")
    ax.set_title(f"{title}\n|max| {m:.3g}", fontsize=7)
    ax.set_xticks([])
    ax.set_yticks([])


def _cop_pixel(cop: np.ndarray, shape: tuple[int, int]) -> tuple[float, float]:
    """Pad metres ``(x, y)`` -> image ``(column, row)`` on an ``(H, W)`` grid (NaN stays NaN)."""
    h, w = shape
    return (cop[0] / PAD_SIZE[0] + 0.5) * w - 0.5, (cop[1] / PAD_SIZE[1] + 0.5) * h - 0.5


def _mark_cops(ax, cops: np.ndarray, shape: tuple[int, int], style: str = "k+", label: str | None = None):
    """Mark both fingers' CoPs ``(2, 2)`` on a side-by-side image of two ``(H, W)`` grids."""
    for f in range(schema.N_FINGERS):
        if np.isfinite(cops[f]).all():
            u, v = _cop_pixel(cops[f], shape)
            ax.plot(u + f * (shape[1] + 1), v, style, ms=8, mew=1.5, label=label if f == 0 else None)


def _tensor_package(window: Mapping) -> dict[str, torch.Tensor]:
    """The ``c_*`` package keys of one window with a batch axis of 1."""
    return {k: torch.as_tensor(np.asarray(window[k]))[None] for k in PACKAGE_KEYS}


def find_window(sampler, event: str | None = None, step: int = 0, in_contact: bool | None = None) -> int:
    """Index of the first window of ``sampler`` whose contact event at ``step`` (0: the interval
    up to +1 s) is ``event`` and, if ``in_contact`` is given, whose fingers are (True: both CoPs
    defined) or are not (False: no CoP defined) in contact at the anchor.  ValueError if none."""
    if event is not None and event not in schema.EVENTS:
        raise ValueError(f"find_window: event must be one of {schema.EVENTS}, got {event!r}")
    for i in range(len(sampler)):
        w = sampler[i]
        if event is not None and int(w["c_event"][step]) != schema.EVENTS.index(event):
            continue
        defined = np.isfinite(w["contact_state"][:, list(schema.COP_COLUMNS)]).all(-1)   # (2,)
        if in_contact is True and not defined.all():
            continue
        if in_contact is False and defined.any():
            continue
        return i
    raise ValueError(f"find_window: no window with event={event!r} at step {step} and in_contact={in_contact}")


# --- HHT inputs ---------------------------------------------------------------------------------

def _state_table(ax, rows: list[str], cols: list[str], cells: list[list[str]], title: str):
    ax.axis("off")
    t = ax.table(cellText=cells, rowLabels=rows, colLabels=cols, cellLoc="right", bbox=[0.3, 0.0, 0.7, 0.9])
    t.auto_set_font_size(False)
    t.set_fontsize(7)
    ax.set_title(title, fontsize=8)


def _fmt(v: float, scale: float = 1.0, digits: int = 3) -> str:
    return "NaN (none)" if not np.isfinite(v) else f"{v * scale:.{digits}g}"


def plot_hht_inputs(window: Mapping) -> plt.Figure:
    """What the teacher's tokenizer reads at the anchor (paper Eqs. obs, hht-mech): the scene
    image, both gel images (CoP marked), robot state, the 8 mechanical channels of both fingers,
    the arm-side wrench history and the 11-d contact state.  14 axes."""
    fig = plt.figure(figsize=(15, 10))
    gs = fig.add_gridspec(4, 8, height_ratios=[1.2, 1, 1, 1.2])
    ax = fig.add_subplot(gs[0, 0:2])
    ax.imshow(window["rgb"][0])
    ax.set_title("scene image I_t", fontsize=8)
    ax.axis("off")
    gel, state = np.asarray(window["gel"]), np.asarray(window["contact_state"], np.float64)
    for f in range(schema.N_FINGERS):
        ax = fig.add_subplot(gs[0, 2 + 2 * f:4 + 2 * f])
        ax.imshow(gel[f])
        cop = state[f, list(schema.COP_COLUMNS)]
        if np.isfinite(cop).all():
            ax.plot(*_cop_pixel(cop, gel.shape[1:3]), "r+", ms=10, mew=2)
        ax.set_title(f"gel image G^{f + 1} (finger {f}), CoP {'+' if np.isfinite(cop).all() else 'undefined'}",
                     fontsize=8)
        ax.axis("off")
    rs = np.asarray(window["robot_state"], np.float64)
    rows = ["ee x, y, z (mm)", "rot6d col 1", "rot6d col 2", "aperture (mm)", "q 1-3 (deg)", "q 4-6 (deg)"]
    vals = [rs[0:3] * 1e3, rs[3:6], rs[6:9], rs[9:10] * 1e3, np.degrees(rs[10:13]), np.degrees(rs[13:16])]
    _state_table(fig.add_subplot(gs[0, 6:8]), rows, ["value"], [[", ".join(f"{x:.3g}" for x in v)] for v in vals],
                 "robot state q_t")
    fields = np.asarray(window["fields"], np.float32)                          # (2, 8, H, W)
    for c, name in enumerate(schema.MECH_CHANNELS):
        ax = fig.add_subplot(gs[1 + c // 4, 2 * (c % 4):2 * (c % 4) + 2])
        _imshow(ax, _side_by_side(fields[0, c], fields[1, c]), f"X: {name} ({UNITS[name]}), fingers 0 | 1",
                signed=name in SIGNED)
    ax = fig.add_subplot(gs[3, 0:4])
    wh = np.asarray(window["wrench_hist"], np.float64)                         # (K, 6)
    t_ms = (np.arange(len(wh)) - (len(wh) - 1)) / schema.RATES["wrench"] * 1e3
    for i, lab in enumerate(("fx", "fy", "fz")):
        ax.plot(t_ms, wh[:, i], color=f"C{i}", label=f"{lab} (N)")
        ax.plot(t_ms, wh[:, 3 + i] * 10, ":", color=f"C{i}", label=f"t{lab[1]} x10 (N m)")
    ax.set_xlabel("ms before the anchor")
    ax.set_title(f"arm-side wrench history w_(t-k:t), k = {len(wh)} ticks (motor-current estimate)", fontsize=8)
    ax.legend(fontsize=6, ncol=3)
    scale = {"area": (1e6, "mm^2"), "cop_x": (1e3, "mm"), "cop_y": (1e3, "mm")}
    rows = [f"{n} ({scale[n][1]})" if n in scale else n for n in schema.CONTACT_STATE]
    cells = [[_fmt(state[f, i], scale.get(n, (1.0,))[0]) for f in range(schema.N_FINGERS)]
             for i, n in enumerate(schema.CONTACT_STATE)]
    _state_table(fig.add_subplot(gs[3, 5:8]), rows, ["finger 0", "finger 1"], cells, "contact state κ_t (11-d)")
    fig.suptitle(f"HHT inputs: {window['episode']} at t = {float(window['anchor_t']):.1f} s", fontsize=10)
    fig.tight_layout()
    return fig


# --- the frozen VAE on gel images -----------------------------------------------------------------

class GelEncoding(NamedTuple):
    images: np.ndarray       # (2, 64, 64, 3) uint8 gel images at the VAE's input size
    latents: np.ndarray      # (2, 16, 8, 8) frozen-VAE latents (the first causal latent)
    recon: np.ndarray        # (2, 64, 64, 3) uint8 decoded latents
    psnr_db: np.ndarray      # (2,) reconstruction PSNR per finger


@torch.no_grad()
def encode_gel(vae, gel: np.ndarray) -> GelEncoding:
    """Both gel images ``(2, Hg, Wg, 3)`` uint8 through the frozen VAE, as the teacher encodes
    them (resized to 64 x 64, one causal latent each), and decoded back."""
    x = torch.as_tensor(np.asarray(gel)).float().permute(0, 3, 1, 2) / 127.5 - 1.0   # (2, 3, Hg, Wg)
    x = F.interpolate(x, size=RGB_SIZE, mode="bilinear", align_corners=False, antialias=True)
    lat = vae.encode_image(x)                                                        # (2, 16, 8, 8)
    rec = vae.decode(lat[:, None], n_frames=1)[:, 0]                                 # (2, 3, 64, 64)
    to_u8 = lambda y: ((y.clamp(-1, 1) + 1) * 127.5).round().byte().permute(0, 2, 3, 1).numpy()  # noqa: E731
    return GelEncoding(to_u8(x), lat.numpy(), to_u8(rec),
                       np.array([float(psnr(rec[f], x[f])) for f in range(len(x))]))


def plot_gel_encoding(enc: GelEncoding) -> plt.Figure:
    """Per finger: the gel image at 64 x 64, its 16 latent channels (8 x 8 each) and the
    decoded latent.  6 axes."""
    fig, axes = plt.subplots(2, 3, figsize=(10, 6.5))
    for f in range(len(enc.images)):
        axes[f, 0].imshow(enc.images[f])
        axes[f, 0].set_title(f"finger {f}: gel image (VAE input)", fontsize=8)
        _imshow(axes[f, 1], frame_mosaic(enc.latents[f]), f"finger {f}: latent 16 x 8 x 8 (channels 0-15)")
        axes[f, 2].imshow(enc.recon[f])
        axes[f, 2].set_title(f"decoded, PSNR {enc.psnr_db[f]:.1f} dB", fontsize=8)
        axes[f, 0].axis("off")
        axes[f, 2].axis("off")
    fig.tight_layout()
    return fig


# --- the contact codec --------------------------------------------------------------------------

@dataclass
class CodecRoundTrip:
    """One window's package and actions packed and unpacked, and the round-trip errors."""
    frames: np.ndarray           # (3, 16, 8, 8) packed contact frames
    unpacked: dict               # codec.unpack of them (numpy, batch axis removed; fields at 8 x 8)
    truth_grid: dict             # c_dD / c_dFz / c_mask of the window area-averaged to 8 x 8
    action_frames: np.ndarray    # (4, 16, 8, 8) packed actions
    actions: np.ndarray          # (16, 7) unpacked actions
    errors: dict                 # {name: max abs error in physical units, or agreement}


def codec_round_trip(window: Mapping, codec: ContactCodec) -> CodecRoundTrip:
    """Pack the window's contact package and action chunk, unpack them, and measure: max abs
    errors of ΔD (mm), ΔF^z (N), mask, slip, wrenches (N / N m) against the 8 x 8 truth, the CoP
    error (mm) where defined, whether NaN CoPs stay NaN, the event match and the action error."""
    pkg = _tensor_package(window)
    frames = codec.pack(pkg)                                                   # (1, 3, 16, 8, 8)
    out = {k: v[0].numpy() for k, v in codec.unpack(frames).items()}
    grid = {k: codec.to_grid(torch.nan_to_num(pkg[k].float()))[0].numpy() for k in ("c_dD", "c_dFz", "c_mask")}
    act = torch.as_tensor(np.asarray(window["actions"]))[None]
    aframes = codec.pack_actions(act)
    back = codec.unpack_actions(aframes)[0].numpy()
    cop_t = np.asarray(window["c_cop"], np.float64)
    half = np.array(PAD_SIZE) / 2
    defined = np.isfinite(cop_t).all(-1)
    cop_err = np.abs(out["c_cop"] - np.clip(cop_t, -half, half))[defined]
    maxabs = lambda a, b: float(np.max(np.abs(np.nan_to_num(np.asarray(a, np.float64)) - b)))   # noqa: E731
    errors = {
        "event_match": float(np.mean(out["c_event"] == np.asarray(window["c_event"]))),
        "dD_mm": maxabs(grid["c_dD"], out["c_dD"]), "dFz_N": maxabs(grid["c_dFz"], out["c_dFz"]),
        "mask": maxabs(np.clip(grid["c_mask"], 0, 1), out["c_mask"]),
        "cop_mm": float(cop_err.max() * 1e3) if cop_err.size else float("nan"),
        "cop_nan_agrees": bool(np.array_equal(~defined, ~np.isfinite(out["c_cop"]).all(-1))),
        "slip": maxabs(window["c_slip"], out["c_slip"]),
        "tip_wrench": maxabs(window["c_wrench"], out["c_wrench"]),
        "arm_wrench": maxabs(window["c_arm_wrench"], out["c_arm_wrench"]),
        "actions": maxabs(window["actions"], back),
    }
    return CodecRoundTrip(frames[0].numpy(), out, grid, aframes[0].numpy(), back, errors)


def plot_codec(window: Mapping, codec: ContactCodec, rt: CodecRoundTrip | None = None) -> plt.Figure:
    """The contact package at +1/+2/+3 s next to its packed 16 x 8 x 8 frame and the unpacked
    result (ΔF^z, CoP bumps, event band, wrench blocks), then the four packed action frames and
    the unpacked actions against the chunk.  26 axes."""
    rt = rt or codec_round_trip(window, codec)
    fig = plt.figure(figsize=(19, 11))
    gs = fig.add_gridspec(4, 7)
    hw = np.asarray(window["c_dFz"]).shape[-2:]
    s = codec.scales
    for j in range(rt.frames.shape[0]):
        fr, ev = rt.frames[j], int(window["c_event"][j])
        ax = fig.add_subplot(gs[j, 0])
        _imshow(ax, _side_by_side(*np.asarray(window["c_dFz"][j], np.float32)), f"+{j + 1} s: ΔF^z (N), recorded")
        _mark_cops(ax, np.asarray(window["c_cop"][j]), hw)
        _imshow(fig.add_subplot(gs[j, 1]), frame_mosaic(fr), f"packed frame j={j + 1} (16 ch, packed units)")
        ax = fig.add_subplot(gs[j, 2])
        _imshow(ax, _side_by_side(*rt.unpacked["c_dFz"][j]), "unpacked ΔF^z at 8 x 8 (N)")
        _mark_cops(ax, rt.unpacked["c_cop"][j], GRID)
        ax = fig.add_subplot(gs[j, 3])
        _imshow(ax, _side_by_side(fr[CH_COP], fr[CH_COP + 1]), "CoP bumps (ch 8, 9)", signed=False)
        _mark_cops(ax, np.asarray(window["c_cop"][j]), GRID, "r+")
        _imshow(fig.add_subplot(gs[j, 4]), fr[CH_EVENT],
                f"event band (ch 12): {schema.EVENTS[ev]} -> {schema.EVENTS[int(rt.unpacked['c_event'][j])]}",
                signed=False)
        blocks = np.concatenate([fr[CH_TIP], np.full((8, 1), np.nan), fr[CH_TIP + 1], np.full((8, 1), np.nan),
                                 fr[CH_ARM]], axis=1)
        _imshow(fig.add_subplot(gs[j, 5]), blocks, "wrench blocks: tip 0 | tip 1 | arm (ch 13-15)")
        ax = fig.add_subplot(gs[j, 6])
        tip_s = np.array([s.tip_force_n] * 3 + [s.tip_torque_nm] * 3)
        arm_s = np.array([s.arm_force_n] * 3 + [s.arm_torque_nm] * 3)
        truth = np.concatenate([np.nan_to_num(window["c_wrench"][j]).reshape(2, 6) / tip_s,
                                np.nan_to_num(window["c_arm_wrench"][j])[None] / arm_s]).ravel()
        back = np.concatenate([rt.unpacked["c_wrench"][j] / tip_s, rt.unpacked["c_arm_wrench"][j][None] / arm_s]).ravel()
        ax.bar(np.arange(18), truth, color="0.7", label="recorded")
        ax.plot(np.arange(18), back, "k.", label="unpacked")
        ax.set_xticks([2.5, 8.5, 14.5], ["tip 0", "tip 1", "arm"], fontsize=7)
        ax.set_title("wrench / scale (fx fy fz tx ty tz)", fontsize=7)
        ax.legend(fontsize=6)
    for k in range(rt.action_frames.shape[0]):
        _imshow(fig.add_subplot(gs[3, k]), frame_mosaic(rt.action_frames[k]),
                f"action frame {k + 1}: rows {4 * k + 1}-{4 * k + 4} (ch d, 8 + d)")
    ax = fig.add_subplot(gs[3, 4:7])
    a = np.asarray(window["actions"], np.float64)
    t = np.arange(1, len(a) + 1) / 10
    for i, lab in enumerate(("dx", "dy", "dz")):
        ax.plot(t, a[:, i] * 1e3, color=f"C{i}", label=f"{lab} (mm)")
        ax.plot(t, rt.actions[:, i] * 1e3, "k.", ms=3)
    ax.plot(t, a[:, 6] * 1e2, color="C3", label="aperture (cm)")
    ax.plot(t, rt.actions[:, 6] * 1e2, "k.", ms=3, label="unpacked")
    ax.set_xlabel("s after the anchor")
    ax.set_title(f"action chunk round trip (max error {rt.errors['actions']:.2g})", fontsize=8)
    ax.legend(fontsize=6, ncol=5)
    fig.suptitle(f"contact codec: {window['episode']} at t = {float(window['anchor_t']):.1f} s", fontsize=10)
    fig.tight_layout()
    return fig

