"""Figures and tables of training runs: loss curves from ``metrics.jsonl``, the HID weights and
terms of a distillation run, and the numbers of a ``report.json``.

``metrics.jsonl`` (:mod:`hapticwam.train.trainer`) has one JSON object per logged step: the
training means over the log interval (``loss``, ``l_*`` terms, ...) and, every ``eval_every``
steps, the evaluation of the EMA model under ``eval/`` keys (a distillation run's HID terms
under ``eval/hid/``).  NaN values are allowed and simply leave gaps.
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Mapping, Sequence

import matplotlib.pyplot as plt
import numpy as np

from hapticwam.train.distill import HID_TERMS, OMEGA_KEYS

EVAL = "eval/"
HID_EVAL = "eval/hid/"
HID_TITLES = {"l_traj": "L_traj (Eq. hid-traj)", "l_evt_kl": "L_evt^S KL (Eq. hid-event)",
              "l_beh": "L_beh (Eq. hid-beh)", "l_acc": "L_ACC (Eq. acc-loss)", "l_act": "L_act (ground truth)",
              "l_vid": "L_vid (ground truth)", "l_w": "L_w (ground truth)", "l_con_ro": "L_con^ro (readout)"}


def read_metrics(path) -> list[dict]:
    """The records of a ``metrics.jsonl`` file (blank lines skipped), in file order."""
    lines = Path(path).read_text().splitlines()
    return [json.loads(ln) for ln in lines if ln.strip()]


def series(records: Sequence[Mapping], key: str) -> tuple[np.ndarray, np.ndarray]:
    """``(steps, values)`` of the records that hold ``key`` (None -> NaN)."""
    rows = [(r["step"], r[key]) for r in records if key in r]
    steps = np.array([s for s, _ in rows], np.int64)
    vals = np.array([np.nan if v is None else float(v) for _, v in rows], np.float64)
    return steps, vals


def loss_keys(records: Sequence[Mapping]) -> list[str]:
    """``loss`` and every training ``l_*`` term present, in first-seen order."""
    seen: dict[str, None] = {}
    for r in records:
        for k in r:
            if k == "loss" or k.startswith("l_"):
                seen.setdefault(k, None)
    return sorted(seen, key=lambda k: (k != "loss", k))


def _grid(n: int, ncols: int = 4, size: tuple[float, float] = (3.6, 2.6)):
    """``n`` axes in rows of ``ncols`` (unused cells removed): ``(fig, [ax, ...])``."""
    ncols = max(1, min(ncols, n))
    nrows = max(1, math.ceil(n / ncols))
    fig, axes = plt.subplots(nrows, ncols, figsize=(size[0] * ncols, size[1] * nrows), squeeze=False)
    flat = list(axes.flat)
    for ax in flat[n:]:
        fig.delaxes(ax)
    return fig, flat[:n]


def _curve(ax, records, key: str, eval_key: str | None, title: str) -> None:
    s, v = series(records, key)
    if s.size:
        ax.plot(s, v, "-", color="C0", label="train")
    if eval_key is not None:
        se, ve = series(records, eval_key)
        if se.size:
            ax.plot(se, ve, "o--", color="C1", label="eval (EMA)")
    vals = np.concatenate([series(records, k)[1] for k in (key, eval_key) if k is not None])
    finite = vals[np.isfinite(vals)]
    if finite.size and finite.min() > 0 and finite.max() / finite.min() > 20:
        ax.set_yscale("log")
    ax.set_title(title, fontsize=8)
    ax.set_xlabel("step", fontsize=7)
    ax.tick_params(labelsize=7)
    if ax.lines:
        ax.legend(fontsize=6)
    else:
        ax.text(0.5, 0.5, "not logged", ha="center", va="center", transform=ax.transAxes, fontsize=8)


def plot_metrics(metrics_jsonl_path, keys: Sequence[str] | None = None) -> plt.Figure:
    """Loss curves: one axis per key (default :func:`loss_keys`: ``loss`` and every ``l_*`` term),
    the training mean per log interval and the EMA evaluation (``eval/<key>``) where logged."""
    records = read_metrics(metrics_jsonl_path)
    keys = list(keys) if keys is not None else loss_keys(records)
    if not keys:
        raise ValueError(f"{metrics_jsonl_path}: no loss terms to plot")
    fig, axes = _grid(len(keys))
    for ax, k in zip(axes, keys):
        _curve(ax, records, k, EVAL + k, k)
    fig.suptitle(f"{Path(metrics_jsonl_path).parent.name}: training curves", fontsize=10)
    fig.tight_layout()
    return fig


def plot_hid_terms(metrics_jsonl_path) -> plt.Figure:
    """A distillation run: ω_j statistics (Eq. hid-w: min / mean / max per log interval, and on
    validation), the frozen teacher's mean uncertainty σ̄ and event mass 1 - p̂(none) that ω is
    made of, then each HID loss term of Eq. student-loss (train and ``eval/hid/``).  10 axes."""
    records = read_metrics(metrics_jsonl_path)
    fig, axes = _grid(2 + len(HID_TERMS))
    ax = axes[0]
    s, lo = series(records, OMEGA_KEYS[0])
    _, hi = series(records, OMEGA_KEYS[1])
    _, mean = series(records, OMEGA_KEYS[2])
    if s.size:
        ax.fill_between(s, lo, hi, color="C0", alpha=0.25, label="train min-max")
        ax.plot(s, mean, "-", color="C0", label="train mean")
    for k, mk in zip(OMEGA_KEYS, ("v", "^", "o")):
        se, ve = series(records, HID_EVAL + k)
        if se.size:
            ax.plot(se, ve, mk, color="C1", label=f"eval {k[6:]}")
    ax.set_title("ω_j = (1 + η(1 - p̂[none])) exp(-σ̄/ρ)", fontsize=8)
    ax.legend(fontsize=6)
    ax.set_xlabel("step", fontsize=7)
    ax = axes[1]
    for k, c in (("teacher_sigma_bar", "C2"), ("teacher_event_mass", "C3")):
        st, vt = series(records, k)
        if st.size:
            ax.plot(st, vt, "-", color=c, label=k.replace("teacher_", "teacher "))
    ax.set_title("what ω is made of: teacher σ̄ and 1 - p̂(none)", fontsize=8)
    ax.set_xlabel("step", fontsize=7)
    if ax.lines:
        ax.legend(fontsize=6)
    for ax, k in zip(axes[2:], HID_TERMS):
        _curve(ax, records, k, HID_EVAL + k, HID_TITLES[k])
    fig.suptitle(f"{Path(metrics_jsonl_path).parent.name}: HID weights and terms", fontsize=10)
    fig.tight_layout()
    return fig


def _num(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, (int, float)):
        return "NaN" if isinstance(v, float) and not math.isfinite(v) else f"{v:.4g}"
    return str(v)


def report_table(report: Mapping) -> str:
    """Markdown tables of a teacher or student ``report.json``: validation loss terms (initial ->
    final), the HID terms and ω (student), event readout and action error against their
    baselines, and the learning-works verdicts."""
    out = [f"**{report.get('kind', '?')}** ({report.get('profile', '?')} profile, {report.get('steps', '?')} steps, "
           f"batch {report.get('batch_size', '?')}; "
           f"{report.get('params', {}).get('trainable', '?')} trainable parameters)", ""]

    def block(title: str, rows: Mapping) -> None:
        out.extend([f"| {title} | initial | final |", "|---|---|---|"])
        out.extend(f"| {k} | {_num(v.get('initial'))} | {_num(v.get('final'))} |" for k, v in rows.items())
        out.append("")

    block("validation loss", report.get("val_loss", {}))
    if "val_hid" in report:
        block("HID term (validation)", report["val_hid"])
    if "omega" in report:
        out.extend(["| ω | min | mean | max |", "|---|---|---|---|"])
        for where, d in report["omega"].items():
            out.append(f"| {where} | {_num(d.get('min'))} | {_num(d.get('mean'))} | {_num(d.get('max'))} |")
        out.append("")
    ev, act = report.get("event", {}), report.get("action", {})
    out.extend(["| readout | model | baseline |", "|---|---|---|",
                f"| event accuracy | {_num(ev.get('event_accuracy'))} | {_num(ev.get('event_majority_accuracy'))} (majority) |",
                f"| event macro-F1 | {_num(ev.get('event_macro_f1'))} | {_num(ev.get('event_majority_macro_f1'))} (majority) |",
                f"| action MSE, sampled | {_num(act.get('action_mse_sampled'))} | {_num(act.get('action_mse_repeat_last'))} (repeat last) |",
                f"| action MSE, one-step x̂0 | {_num(act.get('action_mse_x0'))} | {_num(act.get('action_mse_repeat_last'))} (repeat last) |"])
    if "teacher_val" in report:
        tv = report["teacher_val"]
        out.append(f"| teacher: event accuracy / action MSE sampled | {_num(tv.get('event_accuracy'))} / "
                   f"{_num(tv.get('action_mse_sampled'))} | |")
    out.append("")
    base = report.get("baselines", {})
    out.append("verdicts: " + ", ".join(f"{k} = {_num(v)}" for k, v in base.items()))
    return "\n".join(out)
