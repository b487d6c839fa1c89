"""Does the pinch tell the grip?  What the pads' pinch history says about the squeeze each object
needs, in demonstrations and in closed-loop rollouts (README, *Session 21*).

    rows = pinch_signal({"expert": "runs/ds", "rung 2": "runs/ladder/rollouts/bc_locator_dag1/carton"})
    pinches = {"expert": episode_pinches("runs/ds"), ...}     # one dict per episode
    fig = plot_pinch_signal(pinches); write_pinches_csv(pinches, "pinches.csv"); read_pinches_csv(...)

For every episode with a pinch (both pads pressing, :class:`hapticwam.models.bc.PinchHistory`, the
features a ``BCConfig(touch_history=True)`` rung reads, tick by tick at 10 Hz) it takes the log
stiffness the history shows ``k`` action ticks into the pinch and the log of the grip the scripted
expert would close to on that object (:func:`hapticwam.sim.expert.nominal_force_target` of its
hidden physics), and the speed at which the gripper was closing as the pinch began.  Per dataset
and task: the correlation of the two logs at each ``k``.  And how the pads met the object (README,
*Session 22*): at the first tick one pad presses, the gap of the pads over the object's grip width
(``touch_gap_mm``: a gripper turned off the object's yaw, or off its centre, touches it wide and
pushes it before both pads press), the gripper's yaw off the object's (``yaw_err_deg``, modulo a
half turn) and the ticks until both pads press (``press_lag_ticks``).  On the touch physics the grip a box needs
follows its stiffness (README, *Session 16*), so a pinch read at the expert's slow close carries it;
a pinch that begins after one pad has pushed the object round (rung 2 closing off the box's turn,
*Session 22*) reads mostly that push.
"""
from __future__ import annotations

import csv
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from hapticwam.data import schema
from hapticwam.data.episode import load_episode
from hapticwam.data.manifest import read_manifest
from hapticwam.data.tasks import get_task
from hapticwam.data.ticks import tick_samples
from hapticwam.eval.stats import truthy
from hapticwam.models.bc import pinch_history
from hapticwam.models.locator import half_turn_deg, quat_yaw
from hapticwam.sim.expert import CONTACT_N, nominal_force_target

TICKS = (1, 2, 3)
FZ = schema.CONTACT_STATE.index("fz")
MEET_KEYS = ("touch_gap_mm", "yaw_err_deg", "press_lag_ticks")    # how the pads met the object
SPEED_TICKS = 3            # the closing speed: aperture change over the 0.3 s before the pinch


def episode_pinch(ep, ticks: Sequence[int] = TICKS) -> dict | None:
    """``{"task", "name", "log_target", "closing_mm_s", "log_stiffness": {k: value or None},
    <MEET_KEYS>}`` of one episode's first pinch, or None when its pads never both press."""
    hidden = ep.meta.get("hidden") or {}
    if not {"min_grip_n", "crush_n"} <= set(hidden):
        raise ValueError(f"{ep.name}: meta.hidden must hold min_grip_n and crush_n")
    s = tick_samples(ep, with_rgb=False)
    ph = pinch_history(s["robot_state"], s["contact_state"])
    on = np.flatnonzero(ph[:, 0] > 0)
    if not len(on):
        return None
    i0 = int(on[0])
    ap = s["robot_state"][:, 9].astype(np.float64)
    j = max(i0 - SPEED_TICKS, 0)
    speed = (ap[j] - ap[i0]) / max(float(s["t"][i0] - s["t"][j]), 1e-9)
    stiff = {int(k): (float(ph[i0 + k, 2]) if i0 + k < len(ph) and ph[i0 + k, 0] > 0 else None) for k in ticks}
    fz = np.nan_to_num(np.asarray(s["contact_state"], np.float64))[:, :, FZ]      # (T, 2) pad normal forces
    i1 = int(np.flatnonzero(fz.max(1) > CONTACT_N)[0])                 # one pad presses (at or before both)
    rs = s["robot_state"][i1].astype(np.float64)
    obj_yaw = quat_yaw(s["object_quat"][0])[0]                         # the object's yaw where it started
    d = np.arctan2(rs[4], rs[3]) - obj_yaw                             # rot6d: the tool x axis first
    return {"task": ep.meta["task"], "name": ep.name,
            "log_target": float(np.log(nominal_force_target(float(hidden["min_grip_n"]), float(hidden["crush_n"])))),
            "closing_mm_s": 1e3 * float(speed), "log_stiffness": stiff,
            "touch_gap_mm": 1e3 * float(rs[9] - get_task(ep.meta["task"]).grip_width),
            "yaw_err_deg": float(half_turn_deg(d)),
            "press_lag_ticks": int(i0 - i1)}


def episode_pinches(data_dir, ticks: Sequence[int] = TICKS, split: str | None = None) -> list[dict]:
    """:func:`episode_pinch` of every nominal episode of a dataset (``split``: one split only)."""
    root = Path(data_dir)
    out = []
    for e in read_manifest(root)["episodes"]:
        if e.get("kind") != "nominal" or (split is not None and e.get("split") != split):
            continue
        p = episode_pinch(load_episode(root / e["file"]), ticks)
        if p is not None:
            out.append(p)
    return out


def _corr(x: np.ndarray, y: np.ndarray) -> float | None:
    if len(x) < 3 or np.std(x) == 0 or np.std(y) == 0:
        return None
    return float(np.corrcoef(x, y)[0, 1])


def pinch_table(pinches: Mapping[str, list[dict]], ticks: Sequence[int] = TICKS) -> list[dict]:
    """Rows ``{"data", "task", "episodes", "closing_mm_s", <MEET_KEYS>, "corr_tick<k>", "n_tick<k>"}`` per dataset
    label and task: the correlation of the log stiffness ``k`` ticks into the pinch with the log grip
    the object needs, over the episodes still pinching then."""
    rows = []
    for label, eps in pinches.items():
        for task in sorted({p["task"] for p in eps}):
            sel = [p for p in eps if p["task"] == task]
            row = {"data": label, "task": task, "episodes": len(sel),
                   "closing_mm_s": float(np.median([p["closing_mm_s"] for p in sel]))}
            for key in MEET_KEYS:                  # absent from a pinch table written before session 22
                vals = [p[key] for p in sel if p.get(key) is not None]
                row[key] = float(np.median(vals)) if vals else None
            for k in ticks:
                pts = [(p["log_stiffness"][k], p["log_target"]) for p in sel if p["log_stiffness"].get(k) is not None]
                xy = np.asarray(pts, np.float64).reshape(-1, 2)
                row[f"corr_tick{k}"] = _corr(xy[:, 0], xy[:, 1])
                row[f"n_tick{k}"] = len(xy)
            rows.append(row)
    return rows


def pinch_signal(datasets: Mapping[str, str | Path], ticks: Sequence[int] = TICKS) -> list[dict]:
    """:func:`pinch_table` of ``{label: dataset dir}`` (demonstrations or ``hapticwam rollout`` output)."""
    return pinch_table({label: episode_pinches(d, ticks) for label, d in datasets.items()}, ticks)


def write_pinches_csv(pinches: Mapping[str, list[dict]], path) -> Path:
    """One row per episode: ``data, task, name, log_target, closing_mm_s``, :data:`MEET_KEYS`,
    ``log_stiffness_tick<k>`` (empty where the pinch had ended); :func:`read_pinches_csv` reads it back."""
    ticks = sorted({k for eps in pinches.values() for p in eps for k in p["log_stiffness"]})
    path = Path(path)
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["data", "task", "name", "log_target", "closing_mm_s", *MEET_KEYS,
                    *(f"log_stiffness_tick{k}" for k in ticks)])
        for label, eps in pinches.items():
            for p in eps:
                w.writerow([label, p["task"], p["name"], f"{p['log_target']:.9g}", f"{p['closing_mm_s']:.9g}",
                            *("" if p.get(k) is None else f"{p[k]:.9g}" for k in MEET_KEYS),
                            *("" if p["log_stiffness"].get(k) is None else f"{p['log_stiffness'][k]:.9g}"
                              for k in ticks)])
    return path


def read_pinches_csv(path) -> dict[str, list[dict]]:
    """``{data label: [pinch, ...]}`` from :func:`write_pinches_csv`'s file."""
    out: dict[str, list[dict]] = {}
    with Path(path).open(newline="") as f:
        for r in csv.DictReader(f):
            try:
                stiff = {int(k[len("log_stiffness_tick"):]): (float(v) if v != "" else None)
                         for k, v in r.items() if k.startswith("log_stiffness_tick")}
                p = {"task": r["task"], "name": r["name"], "log_target": float(r["log_target"]),
                     "closing_mm_s": float(r["closing_mm_s"]), "log_stiffness": stiff}
                for k in MEET_KEYS:                # optional: a table written before session 22 lacks them
                    if r.get(k) not in (None, ""):
                        p[k] = int(float(r[k])) if k == "press_lag_ticks" else float(r[k])
            except (KeyError, ValueError) as e:
                raise ValueError(f"{path}: not a pinch table written by write_pinches_csv ({e})") from None
            out.setdefault(r["data"], []).append(p)
    return out


def plot_pinch_signal(pinches: Mapping[str, list[dict]], tick: int = 1):
    """One panel per task: the log grip the object needs against the log stiffness the pinch shows
    ``tick`` ticks in, one colour per dataset (its correlation in the legend)."""
    import matplotlib.pyplot as plt
    tasks = sorted({p["task"] for eps in pinches.values() for p in eps})
    fig, axes = plt.subplots(1, max(len(tasks), 1), figsize=(3.8 * max(len(tasks), 1), 3.2), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        for label, eps in pinches.items():
            pts = np.asarray([(p["log_stiffness"][tick], p["log_target"]) for p in eps
                              if p["task"] == task and p["log_stiffness"].get(tick) is not None]).reshape(-1, 2)
            r = _corr(pts[:, 0], pts[:, 1])
            ax.scatter(pts[:, 0], pts[:, 1], s=8, alpha=0.6,
                       label=f"{label} (n={len(pts)}, r={'n/a' if r is None else f'{r:.2f}'})")
        ax.set_title(task, fontsize=9)
        ax.set_xlabel(f"log stiffness the pinch shows {tick} tick(s) in (log N/m)", fontsize=8)
        ax.legend(fontsize=7)
    axes[0][0].set_ylabel("log grip the object needs (log N)", fontsize=8)
    fig.tight_layout()
    return fig


def plot_pad_meeting(pinches: Mapping[str, list[dict]], tasks: Sequence[str] = ("waffles", "carton")):
    """One panel per task: how far the gripper's yaw was off the object's against the pads' gap over
    its grip width, at the first touch of each episode, one colour per dataset (its medians in the
    legend).  A gripper turned off a box meets it wide and pushes it round (README, *Session 22*)."""
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, len(tasks), figsize=(4.2 * len(tasks), 3.3), squeeze=False, sharey=True)
    for ax, task in zip(axes[0], tasks):
        for label, eps in pinches.items():
            pts = np.asarray([(p["yaw_err_deg"], p["touch_gap_mm"]) for p in eps if p["task"] == task
                              and p.get("yaw_err_deg") is not None and p.get("touch_gap_mm") is not None]).reshape(-1, 2)
            if not len(pts):
                continue
            med = np.median(pts, axis=0)
            ax.scatter(pts[:, 0], pts[:, 1], s=8, alpha=0.5,
                       label=f"{label} (n={len(pts)}; {med[0]:.1f}°, {med[1]:.1f} mm)")
        ax.set_title(task, fontsize=9)
        ax.set_xlabel("gripper yaw off the object's at the first touch (°)", fontsize=8)
        ax.legend(fontsize=7)
    axes[0][0].set_ylabel("pads' gap over the grip width (mm)", fontsize=8)
    fig.tight_layout()
    return fig


def grip_window_rows(trials: Sequence[Mapping], task: str = "egg", physics: str = "uniform") -> list[dict]:
    """Per trial of ``task`` (trial summaries: ``model``, ``task``, ``seed``, ``pinch_peak_n``, ``success``
    and ``cracked`` / ``grasp_label``): the start's hidden holding and crushing forces
    (:func:`hapticwam.sim.tasks.sample_task` of ``physics``), the trial's peak pinch and its end:
    ``"placed"``, ``"damaged"`` (cracked or crushed), ``"slipped"`` (under-grasp) or ``"other"``."""
    from hapticwam.sim.tasks import sample_task
    out = []
    for r in trials:
        if r["task"] != task:
            continue
        hp, _ = sample_task(task, int(r["seed"]), physics)
        label = str(r.get("grasp_label", ""))
        end = ("placed" if truthy(r["success"]) else "damaged" if truthy(r.get("cracked")) or label == "over_grasp"
               else "slipped" if label == "under_grasp" else "other")
        out.append({"model": r["model"], "seed": int(r["seed"]), "min_grip_n": hp.min_grip_n, "crush_n": hp.crush_n,
                    "peak_n": float(r["pinch_peak_n"]), "end": end})
    return out


GRIP_END_COLOURS = {"placed": "tab:green", "damaged": "tab:red", "slipped": "tab:blue", "other": "0.6"}


def plot_grip_window(trials: Sequence[Mapping], models: Sequence[str], task: str = "egg", physics: str = "uniform",
                     fixed_n: float | None = None):
    """One panel per model: every start of ``task`` (ordered by its crush force) as a grey bar from the
    force that holds the object still to the force that damages it, and the trial's peak pinch as a dot
    coloured by how it ended (:func:`grip_window_rows`); ``fixed_n``: a dashed line at a fixed grip's force."""
    import matplotlib.pyplot as plt
    rows = grip_window_rows(trials, task, physics)
    fig, axes = plt.subplots(1, len(models), figsize=(3.6 * len(models), 3.3), squeeze=False, sharey=True)
    for ax, m in zip(axes[0], models):
        sel = sorted((r for r in rows if r["model"] == m), key=lambda r: (r["crush_n"], r["seed"]))
        x = np.arange(len(sel))
        ax.vlines(x, [r["min_grip_n"] for r in sel], [r["crush_n"] for r in sel], color="0.8", lw=5)
        for end, colour in GRIP_END_COLOURS.items():
            pts = [(i, r["peak_n"]) for i, r in zip(x, sel) if r["end"] == end]
            if pts:
                ax.scatter(*zip(*pts), s=16, color=colour, zorder=3, label=f"{end} ({len(pts)})")
        if fixed_n is not None:
            ax.axhline(fixed_n, color="k", ls="--", lw=0.8)
        ax.set_title(f"{m}: {sum(r['end'] == 'placed' for r in sel)}/{len(sel)} {task}s placed", fontsize=9)
        ax.set_xlabel("start, by crush force", fontsize=8)
        ax.legend(fontsize=7, loc="upper left")
    axes[0][0].set_ylabel("peak pinch (N); bar: holding to crush force", fontsize=8)
    fig.tight_layout()
    return fig
