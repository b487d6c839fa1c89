"""Looking at episodes and windows: stream tables and plots (for notebooks and reports)."""
from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np

from hapticwam.configs import WindowConfig
from hapticwam.data import schema
from hapticwam.data.episode import Episode
from hapticwam.data.events import event_timeline


def stream_table(ep: Episode) -> str:
    """Markdown table: every array, its shape, dtype and measured rate."""
    lines = ["| array | shape | dtype | rate (Hz) |", "|---|---|---|---|"]
    for key in sorted(ep.arrays):
        if key == "meta" or key.endswith("/t"):
            continue
        stream = key.split("/")[0]
        t = ep.arrays.get(f"{stream}/t")
        rate = f"{1.0 / np.median(np.diff(t)):.1f}" if t is not None and len(t) > 1 else "-"
        a = ep.arrays[key]
        lines.append(f"| {key} | {tuple(a.shape)} | {a.dtype} | {rate} |")
    return "\n".join(lines)


def plot_event_timeline(ep: Episode, cfg: WindowConfig | None = None, step: float = 0.25) -> plt.Figure:
    """Pinch force, slip and the threshold-derived contact events over an episode."""
    cfg = cfg or WindowConfig()
    tl = event_timeline(ep, cfg, step=step)
    t = ep.times("tactile")
    st = np.asarray(ep.arrays["tactile/state"])
    fig, axes = plt.subplots(2, 1, figsize=(9, 4.5), sharex=True)
    for f in range(schema.N_FINGERS):
        axes[0].plot(t, st[:, f, 2], label=f"fz finger {f}")
        axes[0].plot(t, st[:, f, 9] * 10, ":", label=f"slip x10 finger {f}")
    axes[0].axhline(cfg.contact_force_n, color="k", lw=0.8, ls="--", label="contact threshold")
    axes[0].set_ylabel("N")
    axes[0].legend(fontsize=7, ncol=3)
    ev = np.asarray(tl["event"])
    tt = np.asarray(tl["t"])[1:]
    colors = plt.cm.tab10(np.arange(schema.N_EVENTS))
    for e in range(schema.N_EVENTS):
        m = ev == e
        axes[1].scatter(tt[m], np.full(m.sum(), e), color=colors[e], s=18, label=schema.EVENTS[e])
    axes[1].set_yticks(range(schema.N_EVENTS), schema.EVENTS)
    axes[1].set_xlabel("time (s)")
    axes[1].set_title(f"events between grid points {step:g} s apart")
    fig.tight_layout()
    return fig


def plot_window(w: dict) -> plt.Figure:
    """One training window: the 13 RGB frames, the action chunk and the contact targets."""
    fig = plt.figure(figsize=(15, 7))
    gs = fig.add_gridspec(3, 13, height_ratios=[1.4, 1, 1])
    for k in range(13):
        ax = fig.add_subplot(gs[0, k])
        ax.imshow(w["rgb"][k])
        ax.set_title(f"+{k / 4:.2f}s", fontsize=7)
        ax.axis("off")
    ax = fig.add_subplot(gs[1, :6])
    t_prev = -np.arange(16, 0, -1) / 10
    t_next = np.arange(0, 16) / 10
    for i, lab in enumerate(("dx", "dy", "dz")):
        ax.plot(t_prev, w["prev_chunk"][:, i] * 1000, ":", color=f"C{i}")
        ax.plot(t_next, w["actions"][:, i] * 1000, "-", color=f"C{i}", label=lab)
    ax.axvline(0, color="k", lw=0.8)
    ax.set_ylabel("mm per step")
    ax.set_title("previous chunk (dotted) and action targets")
    ax.legend(fontsize=7)
    ax2 = fig.add_subplot(gs[1, 7:])
    ax2.plot(t_prev, w["prev_chunk"][:, 6] * 1000, ":", color="C3")
    ax2.plot(t_next, w["actions"][:, 6] * 1000, "-", color="C3")
    ax2.set_ylabel("aperture (mm)")
    ax2.axvline(0, color="k", lw=0.8)
    for j in range(3):
        ax = fig.add_subplot(gs[2, 4 * j:4 * j + 4])
        ax.imshow(np.concatenate([w["c_dFz"][j, 0], w["c_dFz"][j, 1]], axis=1), cmap="coolwarm")
        ev = schema.EVENTS[int(w["c_event"][j])]
        ax.set_title(f"+{j + 1} s: dFz (both fingers), event={ev}, slip={np.round(w['c_slip'][j], 2)}", fontsize=8)
        ax.axis("off")
    fig.suptitle(f"window of {w['episode']} at t={w['anchor_t']:.1f} s (action weight {w['action_weight']:.0f})")
    fig.tight_layout()
    return fig
