"""The evaluation report's figures (paper, Main Results, Force Analysis, Contact-Imagination Ablation).

``success.png`` (placements per model and task, 95 % Wilson intervals), ``force.png`` (pinch peak
per trial against F_ref, Eq. force-reference) and, with ablation trials, ``ablation.png`` (the
conditions' placements, and the endpoint-error probe when there is one); drawn from the tables
of :mod:`hapticwam.eval.report`, which calls :func:`write_figures`.
"""
from __future__ import annotations

import io
import math
from pathlib import Path

import numpy as np

from hapticwam.data.tasks import force_reference_tasks, task_names
from hapticwam.eval.report import CONDITION_NAMES, INTACT, MODEL_ORDER, _name, _ordered, sensor_placed
from hapticwam.eval.stats import wilson_interval_percent
from hapticwam.fileio import write_bytes


def _save(fig, path: Path) -> None:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    write_bytes(path, buf.getvalue())


def _bars(ax, groups, series, get, colors=None):
    """Grouped bars with Wilson error bars; get(group, series) -> (k, n) or None."""
    width = 0.8 / max(1, len(series))
    for j, s in enumerate(series):
        xs, ys, lo, hi = [], [], [], []
        for i, g in enumerate(groups):
            kn = get(g, s)
            if kn is None:
                continue
            k, n = kn
            a, b = wilson_interval_percent(k, n)
            r = 100 * k / n
            xs.append(i + (j - (len(series) - 1) / 2) * width)
            ys.append(r), lo.append(r - a), hi.append(b - r)
        ax.bar(xs, ys, width * 0.92, yerr=[lo, hi], capsize=3, label=s, color=None if colors is None else colors[j])
    ax.set_xticks(range(len(groups)), groups)
    ax.set_ylim(0, 105)
    ax.set_ylabel("placement success (%)")
    ax.grid(axis="y", alpha=0.3)


def write_figures(rows, succ, f_ref, abl, probe, out: Path) -> dict[str, Path]:
    """Write the PNG figures into ``out``; returns ``{"success_png": path, ...}``."""
    # Figure objects with the Agg canvas: no pyplot state, so a notebook's backend is left alone
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    def subplots(*shape, **kw):
        fig = Figure(figsize=kw.pop("figsize"))
        FigureCanvasAgg(fig)
        return fig, fig.subplots(*shape, **kw)

    files = {}
    models = _ordered({r["model"] for r in succ}, MODEL_ORDER)
    tasks = _ordered({r["task"] for r in succ if r["task"] != "per_task_mean"}, task_names() + ("pooled",))
    look = {(r["model"], r["task"]): (r["successes"], r["trials"]) for r in succ if r["task"] != "per_task_mean"}
    fig, ax = subplots(figsize=(7, 3.6))
    _bars(ax, tasks, [_name(m) for m in models], lambda g, s: look.get((models[[_name(x) for x in models].index(s)], g)))
    ax.set_title("Placement success with 95% Wilson intervals")
    ax.set_ylim(0, 118), ax.set_yticks(range(0, 101, 20))
    ax.legend(fontsize=8, loc="upper center", ncol=len(models), frameon=False)
    _save(fig, out / "success.png")
    files["success_png"] = out / "success.png"

    intact = [r for r in rows if r["condition"] == INTACT]
    ftasks = _ordered({r["task"] for r in intact}, task_names())
    fig, axes = subplots(1, len(ftasks), figsize=(3.6 * len(ftasks), 3.6), squeeze=False)
    for ax, t in zip(axes[0], ftasks):
        data = [[r["pinch_peak_n"] for r in intact if r["model"] == m and r["task"] == t and sensor_placed(r)]
                for m in models]
        other = [[r["pinch_peak_n"] for r in intact if r["model"] == m and r["task"] == t and not sensor_placed(r)
                  and r["pinch_peak_n"] > 0] for m in models]
        ax.boxplot([d if d else [np.nan] for d in data], positions=range(len(models)), widths=0.5, showfliers=False)
        for i, (d, o) in enumerate(zip(data, other)):
            jitter = (np.arange(len(d)) % 7 - 3) * 0.04                     # deterministic strip
            ax.plot(i + jitter, d, "o", ms=3.5, alpha=0.75, color=f"C{i}", label="placements" if i == 0 else None)
            ax.plot(i + 0.3 + (np.arange(len(o)) % 3) * 0.04, o, "x", ms=4, color="0.45",
                    label="other trials" if i == 0 else None)
        if t in force_reference_tasks() and math.isfinite(f_ref):
            ax.axhline(f_ref, color="crimson", ls="--", lw=1, label=f"F_ref = {f_ref:.1f} N")
        top = max([f_ref if math.isfinite(f_ref) else 0.0] + [v for d in data + other for v in d])
        ax.set_ylim(0, 1.1 * top if top > 0 else 1.0)
        ax.set_xticks(range(len(models)), [_name(m).replace(" (Ours)", "") for m in models], fontsize=8)
        ax.set_title(f"{t}: pinch peak per trial")
        ax.set_ylabel("pinch peak (N)")
        ax.grid(axis="y", alpha=0.3)
    handles = {}
    for ax in axes[0]:
        for h, lab in zip(*ax.get_legend_handles_labels()):
            handles.setdefault(lab, h)
    fig.legend(list(handles.values()), [lab.replace("placements", "sensor-defined placements") for lab in handles],
               loc="lower center", ncol=len(handles), fontsize=8, frameon=False, bbox_to_anchor=(0.5, -0.06))
    _save(fig, out / "force.png")
    files["force_png"] = out / "force.png"

    if abl:
        panels = 2 if probe else 1
        fig, axes = subplots(1, panels, figsize=(6 + 3 * (panels - 1), 3.6), squeeze=False)
        groups = list(dict.fromkeys(r["task"] for r in abl))
        conds = list(dict.fromkeys(r["condition"] for r in abl))
        lk = {(r["task"], r["condition"]): (r["successes"], r["trials"]) for r in abl}
        names = [CONDITION_NAMES.get(c, c) for c in conds]
        _bars(axes[0][0], groups, names, lambda g, s: lk.get((g, conds[names.index(s)])))
        axes[0][0].set_title("Contact-imagination ablation")
        axes[0][0].set_ylim(0, 118), axes[0][0].set_yticks(range(0, 101, 20))
        axes[0][0].legend(fontsize=8, loc="upper center", ncol=len(conds), frameon=False)
        if probe:
            ax = axes[0][1]
            keys = [k for k in probe if k != "no_move"]
            ax.bar(range(len(keys)), [probe[k] for k in keys], color="slategray")
            if "no_move" in probe:
                ax.axhline(probe["no_move"], color="crimson", ls="--", lw=1, label=f"no move {probe['no_move']:.1f} mm")
                ax.legend(fontsize=8)
            ax.set_xticks(range(len(keys)), [CONDITION_NAMES.get(k, k) for k in keys], fontsize=8)
            ax.set_ylabel("terminal endpoint error (mm)")
            ax.set_title("Offline endpoint-error probe")
        _save(fig, out / "ablation.png")
        files["ablation_png"] = out / "ablation.png"
    return files
