"""Closed-loop diagnostics of one trial: why it failed, not only whether.

* :func:`phase_reached` -- the furthest of ``approached`` (TCP within 3 cm of the object's start
  in the plane and within 6 cm above it), ``touched``, ``grasped`` (both sensing faces on the
  object long enough to count as held), ``lifted``, ``placed``;
* :func:`expert_path_distance` -- the TCP's distance from the scripted expert's TCP path from the
  same start, at every action tick (time-aligned), with its mean over the episode and the time
  at which it first exceeds 5 cm;
* :func:`grasp_attempt` -- where the policy tried to grasp: the TCP when the gripper first closes
  by more than 1 cm from its widest opening so far, against the object's start position (a
  policy that ignores the object closes at one spot whatever the start: the ladder's
  *tracking* slope of grasp points on object positions is then ~0; the expert's is ~1);
* :class:`ExpertReferences` -- the expert's trace per (task, seed), computed once on a private,
  non-rendering rig and cached as ``<dir>/<task>__<seed>__<cap>s.npz``.
"""
from __future__ import annotations


import numpy as np

from hapticwam.configs import SimConfig
from hapticwam.data.events import tick_at
from hapticwam.sim.expert import ExpertTraces

PHASES = ("none", "approached", "touched", "grasped", "lifted", "placed")
APPROACH_XY_M = 0.03
APPROACH_Z_M = 0.06
DIVERGE_M = 0.05


# how a trial ended, first match wins (trial_ending)
ENDINGS = ("placed", "protective stop", "cracked", "held, not placed", "touched, never held", "never touched")


def trial_ending(row) -> str:
    """How one trial ended, one of :data:`ENDINGS`, from its summary row (``success``,
    ``protective_stop``, ``cracked``, ``phase``; booleans or the ``"True"`` / ``"False"`` of trials.csv)."""
    def flag(key: str) -> bool:
        v = row.get(key, False)
        return v == "True" if isinstance(v, str) else bool(v)
    if flag("success"):
        return "placed"
    if flag("protective_stop"):
        return "protective stop"
    if flag("cracked"):
        return "cracked"
    phase = row.get("phase")
    if phase in ("grasped", "lifted", "placed"):
        return "held, not placed"
    return "touched, never held" if phase == "touched" else "never touched"


def phase_reached(arrays: dict, outcome: dict) -> dict:
    """``{"phase", "approached", ...}`` from a recorded trial's arrays and outcome dict."""
    ee = arrays["robot/ee_pos"]
    obj0 = arrays["object/pos"][0]
    d_xy = np.linalg.norm(ee[:, :2] - obj0[None, :2], axis=1)
    approached = bool(np.any((d_xy < APPROACH_XY_M) & (ee[:, 2] - obj0[2] < APPROACH_Z_M)))
    flags = {"approached": approached, "touched": bool(outcome.get("touched")),
             "grasped": int(outcome.get("level", 0)) >= 1 or bool(outcome.get("lifted")),
             "lifted": bool(outcome.get("lifted")), "placed": bool(outcome.get("success"))}
    phase = "none"
    for p in PHASES[1:]:
        if flags[p]:
            phase = p
    return {"phase": phase, **flags}


def expert_path_distance(arrays: dict, trace: dict) -> dict:
    """Distance (mm) of the trial's TCP from the expert's at the expert's action ticks."""
    t_e = np.asarray(trace["t"], np.float64)
    tcp_e = np.asarray(trace["tcp"], np.float64)
    t_r = arrays["robot/t"]
    i = np.clip(tick_at(t_r, t_e), 0, len(t_r) - 1)
    d = np.linalg.norm(arrays["robot/ee_pos"][i] - tcp_e, axis=1)
    over = np.flatnonzero(d > DIVERGE_M)
    return {"t": t_e.round(3).tolist(), "dist_mm": (1e3 * d).round(2).tolist(),
            "mean_mm": float(1e3 * d.mean()), "max_mm": float(1e3 * d.max()),
            "diverge_t": float(t_e[over[0]]) if over.size else None}


CLOSE_START_M = 0.01


def grasp_attempt(arrays: dict) -> dict | None:
    """``{"t", "tcp", "object", "err_mm", "err_xy_mm"}`` at the first closing of the gripper (the
    measured aperture 1 cm below its running maximum), or None if it never closes."""
    ap = np.asarray(arrays["robot/gripper"], np.float64).reshape(-1)
    if ap.size == 0:
        return None
    closing = np.flatnonzero(ap < np.maximum.accumulate(ap) - CLOSE_START_M)
    if not closing.size:
        return None
    i = int(closing[0])
    tcp = np.asarray(arrays["robot/ee_pos"][i], np.float64)
    obj = np.asarray(arrays["object/pos"][0], np.float64)
    return {"t": float(arrays["robot/t"][i]), "tcp": tcp.round(5).tolist(), "object": obj.round(5).tolist(),
            "err_mm": float(1e3 * np.linalg.norm(tcp - obj)), "err_xy_mm": float(1e3 * np.linalg.norm(tcp[:2] - obj[:2]))}


def tracking_slope(grasp_xy: np.ndarray, object_xy: np.ndarray) -> float | None:
    """Least-squares slope of grasp points on object start positions (both ``(N, 2)``, pooled over
    x and y after removing each axis' mean): ~1 when a policy follows the object, ~0 when it
    closes at one spot whatever the start; None with fewer than 3 attempts."""
    g, o = np.asarray(grasp_xy, np.float64), np.asarray(object_xy, np.float64)
    if len(g) < 3:
        return None
    g, o = g - g.mean(0), o - o.mean(0)
    den = float((o * o).sum())
    return float((g * o).sum() / den) if den > 0 else None


class ExpertReferences(ExpertTraces):
    """Expert traces per (task, seed), cached on disk in ``cache_dir`` (module docstring)."""

    def __init__(self, cache_dir, sim: SimConfig | None = None):
        super().__init__(sim, cache_dir)
