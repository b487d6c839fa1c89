"""A model's outputs, as figures: its sampled contact package and action chunk on one window,
and ACC over the replans of a rollout (paper, Structured Contact Prediction, Anticipatory
Contact Coupling).

Re-exported by :mod:`hapticwam.eval.inspect` (its docstring lists every figure and its axes).
"""
from __future__ import annotations

from typing import Mapping, Sequence

import matplotlib.pyplot as plt
import numpy as np
import torch
import torch.nn.functional as F

from hapticwam.configs import PolicyConfig
from hapticwam.data import schema
from hapticwam.data.windows import collate
from hapticwam.eval.inspect_tactile import _imshow, _side_by_side
from hapticwam.models.contact_codec import PAD_SIZE

EVENT_COLORS = plt.cm.tab10(np.arange(schema.N_EVENTS))


# --- a model's sampled package ------------------------------------------------------------------

@torch.no_grad()
def sample_window(model, window: Mapping, n_steps: int | None = None, seed: int = 0):
    """One sampled candidate of ``model`` (teacher or student) on one window
    (:class:`~hapticwam.models.wam.SampleOutput`, B = K = 1); the student ignores tactile keys."""
    batch = {k: v for k, v in collate([dict(window)]).items() if isinstance(v, np.ndarray)}
    model.eval()
    return model.sample(batch, n_candidates=1, n_steps=n_steps or PolicyConfig().flow_steps,
                        generator=torch.Generator().manual_seed(seed))


def plot_predicted_package(models, window: Mapping, n_steps: int | None = None, seed: int = 0) -> plt.Figure:
    """Sampled contact package and action chunk of one model (or ``{name: model}``) against the
    window's ground truth: per step the event-head probabilities, ΔF^z (recorded at 8 x 8, then
    each model), CoPs on the pad and the forces; then the chunk's position and aperture.
    ``3 (4 + n) + 2`` axes for n models; all use the same noise seed."""
    models = dict(models) if isinstance(models, Mapping) else {"model": models}
    outs = {name: sample_window(m, window, n_steps, seed) for name, m in models.items()}
    codec = next(iter(models.values())).codec
    n, ncol = len(models), 4 + len(models)
    fig = plt.figure(figsize=(2.6 * ncol + 2, 10))
    gs = fig.add_gridspec(4, ncol)
    truth_dfz = codec.to_grid(torch.nan_to_num(torch.as_tensor(np.asarray(window["c_dFz"])).float())).numpy()
    width = 0.8 / n
    for j in range(truth_dfz.shape[0]):
        ev = int(window["c_event"][j])
        ax = fig.add_subplot(gs[j, 0])
        for i, (name, o) in enumerate(outs.items()):
            ax.bar(np.arange(schema.N_EVENTS) + (i - (n - 1) / 2) * width, o.event_probs[0, 0, j].numpy(), width,
                   color=f"C{i}", label=name)
        ax.axvspan(ev - 0.45, ev + 0.45, color="0.85", zorder=0)
        ax.set_xticks(range(schema.N_EVENTS), schema.EVENTS, fontsize=6)
        ax.set_ylim(0, 1)
        ax.set_title(f"+{j + 1} s: event head p̂ (true: {schema.EVENTS[ev]}, shaded)", fontsize=7)
        ax.legend(fontsize=6)
        _imshow(fig.add_subplot(gs[j, 1]), _side_by_side(*truth_dfz[j]), "recorded ΔF^z (8 x 8, N)")
        for i, (name, o) in enumerate(outs.items()):
            _imshow(fig.add_subplot(gs[j, 2 + i]), _side_by_side(*o.package["c_dFz"][0, 0, j].numpy()),
                    f"{name}: ΔF^z (N)")
        ax = fig.add_subplot(gs[j, 2 + n])
        ax.add_patch(plt.Rectangle((-PAD_SIZE[0] / 2e-3, -PAD_SIZE[1] / 2e-3), PAD_SIZE[0] * 1e3, PAD_SIZE[1] * 1e3,
                                   fill=False, color="0.5"))
        for f, mk in enumerate("os"):
            c = np.asarray(window["c_cop"][j, f], np.float64) * 1e3
            ax.plot(c[0], c[1], "k" + mk, mfc="none", ms=9, label=f"recorded f{f}")
            for i, (name, o) in enumerate(outs.items()):
                p = o.package["c_cop"][0, 0, j, f].numpy() * 1e3
                ax.plot(p[0], p[1], mk, color=f"C{i}", ms=5, label=f"{name} f{f}")
        ax.set_xlim(-20, 20)
        ax.set_ylim(-15, 15)
        ax.set_aspect("equal")
        ax.set_title("CoP on the pad (mm; none drawn = undefined)", fontsize=7)
        ax.legend(fontsize=5, ncol=2)
        ax = fig.add_subplot(gs[j, 3 + n])
        labels = ["tip0 fz", "tip1 fz", "arm fx", "arm fy", "arm fz"]
        pick = lambda tip, arm: np.r_[tip[0, 2], tip[1, 2], arm[:3]]          # noqa: E731
        ax.bar(np.arange(5), pick(np.nan_to_num(window["c_wrench"][j]), np.nan_to_num(window["c_arm_wrench"][j])),
               color="0.7", label="recorded")
        for i, (name, o) in enumerate(outs.items()):
            ax.plot(np.arange(5), pick(o.package["c_wrench"][0, 0, j].numpy(), o.package["c_arm_wrench"][0, 0, j].numpy()),
                    "o", color=f"C{i}", label=name)
        ax.set_xticks(range(5), labels, fontsize=6)
        ax.set_title("forces (N)", fontsize=7)
        ax.legend(fontsize=6)
    a = np.asarray(window["actions"], np.float64)
    t = np.arange(1, len(a) + 1) / 10
    ax = fig.add_subplot(gs[3, : ncol // 2])
    for d, lab in enumerate(("x", "y", "z")):
        ax.plot(t, np.cumsum(a[:, d]) * 1e3, color="k", ls=("-", "--", ":")[d], label=f"recorded {lab}")
        for i, (name, o) in enumerate(outs.items()):
            ax.plot(t, np.cumsum(o.actions[0, 0, :, d].numpy()) * 1e3, color=f"C{i}", ls=("-", "--", ":")[d],
                    label=f"{name} {lab}")
    ax.set_title("chunk: cumulative end-effector displacement (mm)", fontsize=8)
    ax.set_xlabel("s after the anchor")
    ax.legend(fontsize=6, ncol=3)
    ax = fig.add_subplot(gs[3, ncol // 2:])
    ax.plot(t, a[:, 6] * 1e3, "k", label="recorded")
    for i, (name, o) in enumerate(outs.items()):
        ax.plot(t, o.actions[0, 0, :, 6].numpy() * 1e3, color=f"C{i}", label=name)
    ax.set_title("chunk: gripper aperture (mm)", fontsize=8)
    ax.set_xlabel("s after the anchor")
    ax.legend(fontsize=6)
    fig.suptitle(f"sampled package vs recorded: {window['episode']} at t = {float(window['anchor_t']):.1f} s",
                 fontsize=10)
    fig.tight_layout()
    return fig


# --- ACC over a rollout -------------------------------------------------------------------------

def _records(records: Sequence) -> list:
    from hapticwam.policy.replan import ReplanRecord
    return [r if isinstance(r, ReplanRecord) else ReplanRecord.from_dict(r) for r in records]


def acc_trace(records: Sequence, model=None) -> dict[str, np.ndarray]:
    """Per replan (R records, as :class:`ReplanRecord` or their dicts): ``t``, ``gate`` g,
    ``p_evt (R, 5)``, ``p_contact`` of the chosen candidate, ``veto``; with ``model`` also the
    event weight ``b = Σ_e p_e softplus(ζ_e)`` (Eq. acc-event-weight), the key bias ``bias = b g``,
    ``mu (depth,)``, ``per_block = μ_ℓ b g (R, depth)`` (Eq. acc-bias) and ``softplus_zeta (5,)``."""
    recs = _records(records)
    if not recs:
        raise ValueError("acc_trace: no replan records")
    out = {"t": np.array([r.t for r in recs], np.float64), "gate": np.array([r.gate for r in recs], np.float64),
           "p_evt": np.stack([np.asarray(r.p_evt, np.float64) for r in recs]),
           "p_contact": np.array([float(r.p_contact[r.chosen]) for r in recs]),
           "veto": np.array([r.veto_applied for r in recs], bool)}
    if model is not None:
        acc = model.acc
        with torch.no_grad():
            sz = F.softplus(acc.zeta.detach().double()).numpy()
            mu = acc.mu.detach().double().numpy()
        out["softplus_zeta"], out["mu"] = sz, mu
        out["b"] = out["p_evt"] @ sz
        out["bias"] = out["b"] * out["gate"]
        out["per_block"] = out["bias"][:, None] * mu[None]
    return out


def acc_table(records: Sequence, model=None) -> str:
    """Markdown table of the replans: time, gate, most likely ACC event, b(p) g (with ``model``),
    chosen candidate, veto and playback."""
    recs, tr = _records(records), acc_trace(records, model)
    head = "| replan | t (s) | gate g | ACC event (p) | b(p) g | chosen | veto | playback |"
    lines = [head, "|" + "---|" * 8]
    for i, r in enumerate(recs):
        e = int(np.argmax(tr["p_evt"][i]))
        bg = f"{tr['bias'][i]:.3f}" if "bias" in tr else "-"
        lines.append(f"| {r.index} | {r.t:.1f} | {r.gate:.3f} | {schema.EVENTS[e]} ({tr['p_evt'][i, e]:.2f}) | {bg} "
                     f"| {r.chosen} | {'yes' if r.veto_applied else 'no'} | {r.playback} |")
    return "\n".join(lines)


def plot_acc_over_rollout(records: Sequence, model=None) -> plt.Figure:
    """ACC over the replans of a rollout: the gate g (with the chosen candidate's contact
    probability and vetoes), the event distribution p_evt, the typed bias b(p) g and μ_ℓ b(p) g
    per block, the per-block scales μ_ℓ and softplus(ζ_e).  The last four need ``model`` (the
    policy's HapticWAM); without it they say so.  6 axes."""
    tr = acc_trace(records, model)
    t = tr["t"]
    fig, axes = plt.subplots(2, 3, figsize=(15, 7))
    ax = axes[0, 0]
    ax.plot(t, tr["gate"], "o-", label="ACC gate g_t")
    ax.plot(t, tr["p_contact"], "s--", ms=4, label="chosen: 1 - p̂(none) at +1 s")
    if tr["veto"].any():
        ax.plot(t[tr["veto"]], tr["gate"][tr["veto"]], "rx", ms=10, label="closing veto")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title("gate g_t (Eq. acc-gate) per replan", fontsize=8)
    ax.legend(fontsize=6)
    ax = axes[0, 1]
    width = 0.8 * (float(np.min(np.diff(t))) if len(t) > 1 and np.all(np.diff(t) > 0) else 1.0)
    bottom = np.zeros(len(t))
    for e in range(schema.N_EVENTS):                                           # stacked bars, one per replan
        ax.bar(t, tr["p_evt"][:, e], width, bottom=bottom, color=EVENT_COLORS[e], label=schema.EVENTS[e])
        bottom += tr["p_evt"][:, e]
    ax.set_ylim(0, 1)
    ax.set_title("event distribution p_evt (Eq. acc-events)", fontsize=8)
    ax.legend(fontsize=6, loc="lower left")
    if model is None:
        for a in axes.flat[2:]:
            a.text(0.5, 0.5, "pass model= to show b(p) g and μ_ℓ", ha="center", va="center", fontsize=8)
            a.set_xticks([])
            a.set_yticks([])
    else:
        ax = axes[0, 2]
        ax.plot(t, tr["bias"], "o-", color="C2")
        ax.set_xlabel("replan time (s)")
        ax.set_title("typed bias b(p_evt) g_t on haptic keys (Eqs. acc-bias, acc-event-weight)", fontsize=7)
        ax = axes[1, 0]
        pb = tr["per_block"].T                                                  # (depth, R)
        m = max(float(np.abs(pb).max()), 1e-12)
        ax.imshow(pb, aspect="auto", cmap="coolwarm", vmin=-m, vmax=m, interpolation="nearest")
        ax.set_xticks(range(len(t)), [f"{x:.1f}" for x in t], fontsize=6)
        ax.set_yticks(range(pb.shape[0]))
        ax.set_xlabel("replan time (s)")
        ax.set_ylabel("block ℓ")
        ax.set_title(f"μ_ℓ b(p) g added to haptic-key scores (|max| {m:.3g})", fontsize=8)
        ax = axes[1, 1]
        ax.bar(np.arange(len(tr["mu"])), tr["mu"], color="C4")
        ax.set_xticks(range(len(tr["mu"])))
        ax.axhline(0, color="k", lw=0.6)
        ax.set_xlabel("block ℓ")
        ax.set_title("per-block scales μ_ℓ (start at zero)", fontsize=8)
        ax = axes[1, 2]
        ax.bar(np.arange(schema.N_EVENTS), tr["softplus_zeta"], color=EVENT_COLORS)
        ax.set_xticks(range(schema.N_EVENTS), schema.EVENTS, fontsize=7)
        ax.set_title("event weights softplus(ζ_e) (ζ starts at 0: ln 2)", fontsize=8)
    for a in axes[0, :2]:
        a.set_xlabel("replan time (s)")
    fig.tight_layout()
    return fig
