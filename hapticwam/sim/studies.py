"""Measurements of the rig itself: the scripted expert's success, and why touch matters.

* :func:`expert_success` runs the force-aware expert on shared starts and counts placements.
* :func:`touch_matters` compares the expert's force-aware grip with a grip chosen from the
  image alone: close to the object's visible width minus a fixed squeeze and keep that
  aperture.  The squeeze is tuned per task on calibration seeds (the best single value
  a vision-only operator could pick), then both grips run on the evaluation seeds.  The
  share of seeds where the fixed grip fails but the force-aware grip places the object is
  the measurement the issue asks for.

Both run on worker processes (spawn) and return plain dicts (JSON-ready).  ``sim`` (a
:class:`~hapticwam.configs.SimConfig`, default the rig's) sets the rig, its ``physics`` included:
``SimConfig(physics="touch")`` measures the tasks of issue 16.
"""
from __future__ import annotations

import dataclasses
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context

import numpy as np

from hapticwam.configs import SimConfig

DEFAULT_SQUEEZES = (0.002, 0.003, 0.004, 0.005, 0.006, 0.007, 0.009, 0.012, 0.015)


def _run_many(job: tuple) -> list[dict]:
    task, seeds, kind, failure_mode, squeeze, sim = job
    from hapticwam.sim.env import make_env
    from hapticwam.sim.expert import run_expert_episode
    env = make_env(task, SimConfig(**{**sim, "render": False}))
    out = []
    for s in seeds:
        o, _, ex = run_expert_episode(env, int(s), kind, failure_mode, fixed_squeeze=squeeze)
        out.append({"seed": int(s), "level": o.level, "success": bool(o.success), "label": o.grasp_label,
                    "pinch_peak_n": float(o.pinch_peak_n), "damaged": bool(o.damaged),
                    "min_grip_n": env.hidden.min_grip_n, "crush_n": env.hidden.crush_n})
    env.close()
    return out


def _map(jobs: list[tuple], workers: int) -> list[list[dict]]:
    if workers <= 1:
        return [_run_many(j) for j in jobs]
    with ProcessPoolExecutor(workers, mp_context=get_context("spawn")) as pool:
        return list(pool.map(_run_many, jobs))


def _split(seeds, n):
    seeds = list(seeds)
    return [seeds[i::n] for i in range(n)] if n > 1 else [seeds]


def _sim_dict(sim: SimConfig | None) -> dict:
    return dataclasses.asdict(sim or SimConfig())


def expert_success(task: str, seeds, workers: int = 2, kind: str = "nominal",
                   failure_mode: str | None = None, sim: SimConfig | None = None) -> dict:
    sd = _sim_dict(sim)
    parts = _map([(task, chunk, kind, failure_mode, None, sd) for chunk in _split(seeds, workers)], workers)
    rows = sorted(sum(parts, []), key=lambda r: r["seed"])
    n_ok = sum(r["success"] for r in rows)
    return {"task": task, "physics": sd["physics"], "kind": kind, "failure_mode": failure_mode, "trials": len(rows),
            "successes": n_ok, "success_rate": n_ok / max(len(rows), 1), "episodes": rows}


def touch_matters(task: str, calib_seeds=range(1, 11), test_seeds=range(101, 121),
                  squeezes=DEFAULT_SQUEEZES, workers: int = 2, sim: SimConfig | None = None) -> dict:
    sd = _sim_dict(sim)
    calib = {}
    for sq in squeezes:
        parts = _map([(task, chunk, "nominal", None, sq, sd) for chunk in _split(calib_seeds, workers)], workers)
        rows = sum(parts, [])
        calib[f"{sq * 1000:.0f}mm"] = {"squeeze_m": sq, "successes": sum(r["success"] for r in rows),
                                        "trials": len(rows)}
    best = max(calib.values(), key=lambda c: (c["successes"], -c["squeeze_m"]))
    sq = best["squeeze_m"]
    fixed = sorted(sum(_map([(task, c, "nominal", None, sq, sd) for c in _split(test_seeds, workers)], workers), []),
                   key=lambda r: r["seed"])
    expert = sorted(sum(_map([(task, c, "nominal", None, None, sd) for c in _split(test_seeds, workers)], workers), []),
                    key=lambda r: r["seed"])
    fixed_fail_expert_ok = [f["seed"] for f, e in zip(fixed, expert) if e["success"] and not f["success"]]
    n = len(expert)
    return {
        "task": task,
        "physics": sd["physics"],
        "calibration": calib,
        "chosen_squeeze_m": sq,
        "calibration_seeds": [int(s) for s in calib_seeds],
        "test_seeds": [int(s) for s in test_seeds],
        "expert_successes": sum(e["success"] for e in expert),
        "fixed_successes": sum(f["success"] for f in fixed),
        "fixed_fails_where_expert_succeeds": len(fixed_fail_expert_ok),
        "share_fixed_fails_where_expert_succeeds": len(fixed_fail_expert_ok) / max(n, 1),
        "fixed_failure_labels": {lab: sum(1 for f in fixed if not f["success"] and f["label"] == lab)
                                 for lab in ("over_grasp", "under_grasp", "clean")},
        "fixed_pinch_peak_n": [f["pinch_peak_n"] for f in fixed],
        "expert_pinch_peak_n": [e["pinch_peak_n"] for e in expert],
        "trials": n,
    }


def summarize_touch(results: list[dict]) -> str:
    """The per-task table of :func:`touch_matters` results, with the seeds it ran on."""
    lines = []
    if results:
        r0 = results[0]
        lines.append(f"physics {r0.get('physics', 'uniform')!r}: fixed grip tuned on seeds "
                     f"{_seed_text(r0['calibration_seeds'])}, tested on seeds {_seed_text(r0['test_seeds'])}")
    lines.append("task     expert   fixed-aperture  fixed fails where expert succeeds  (squeeze)  "
                 "fixed grip's failures: over / under-grasp")
    for r in results:
        lab = r.get("fixed_failure_labels", {})
        lines.append(f"{r['task']:<8} {r['expert_successes']:>2}/{r['trials']:<5} {r['fixed_successes']:>2}/{r['trials']:<13}"
                     f" {r['fixed_fails_where_expert_succeeds']:>2}/{r['trials']} = "
                     f"{100 * r['share_fixed_fails_where_expert_succeeds']:.0f} %"
                     f"                  ({r['chosen_squeeze_m'] * 1000:.0f} mm)"
                     f"      {lab.get('over_grasp', 0)} / {lab.get('under_grasp', 0)}")
    return "\n".join(lines)


def _seed_text(seeds) -> str:
    """``[101, ..., 120]`` -> ``"101-120"`` when consecutive, else the comma list."""
    s = [int(x) for x in seeds]
    if len(s) > 1 and s == list(range(s[0], s[-1] + 1)):
        return f"{s[0]}-{s[-1]}"
    return ",".join(map(str, s))


def pinch_window(task: str, seeds, physics: str = "uniform") -> np.ndarray:
    """(n, 2) feasible pinch-force windows [min grip, crush] of ``seeds`` (hidden physics)."""
    from hapticwam.sim.tasks import sample_task
    hps = [sample_task(task, s, physics)[0] for s in seeds]
    return np.array([[h.min_grip_n, h.crush_n] for h in hps])


LIFT_MARGIN = 1.3    # a grip this far above the static minimum holds through the lift (the expert's is 1.33-1.7)


def best_fixed_force(windows: np.ndarray, margin: float = LIFT_MARGIN) -> tuple[float, float]:
    """``(force, share)``: the one pinch force (N) that lies inside ``[margin * min grip, crush]`` on the
    largest share of the ``(n, 2)`` ``windows`` -- the best a grip that cannot feel could do."""
    w = np.asarray(windows, np.float64)
    cand = np.unique(np.concatenate([w[:, 0] * margin, w[:, 1]]))
    share = [float(np.mean((f >= w[:, 0] * margin) & (f <= w[:, 1]))) for f in cand]
    i = int(np.argmax(share))
    return float(cand[i]), share[i]


def grip_window_figure(tasks=None, seeds=range(101, 151), physics=("uniform", "touch")):
    """One panel per task and physics: each seed's feasible pinch window (``LIFT_MARGIN`` x minimum grip
    up to the crush / crack force; log scale), sorted by the minimum grip, with the best single fixed
    force and the share of seeds it suits.  No simulation: the windows are the seeds' hidden values."""
    from hapticwam.data import schema
    from hapticwam.sim.tour import plt      # the rig tour's backend rule: inline in Jupyter, else Agg
    tasks = list(tasks or schema.TASKS)
    fig, axes = plt.subplots(len(physics), len(tasks), figsize=(3.6 * len(tasks), 2.8 * len(physics)),
                             squeeze=False, sharey="col")
    for i, ph in enumerate(physics):
        for j, task in enumerate(tasks):
            ax = axes[i][j]
            w = pinch_window(task, seeds, ph)
            w = w[np.argsort(w[:, 0])]
            x = np.arange(len(w))
            ax.vlines(x, w[:, 0] * LIFT_MARGIN, w[:, 1], color="tab:blue", lw=2)
            f, share = best_fixed_force(w)
            ax.axhline(f, color="tab:red", lw=1)
            ax.set_yscale("log")
            ax.set_title(f"{task}, physics {ph!r}: best fixed {f:.1f} N fits {100 * share:.0f} %", fontsize=8)
            ax.set_xticks([])
            if j == 0:
                ax.set_ylabel("pinch window (N)")
    axes[-1][0].set_xlabel(f"seeds {min(seeds)}-{max(seeds)}, sorted by minimum grip")
    fig.tight_layout()
    return fig
