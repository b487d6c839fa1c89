"""Closed-loop diagnostics of one trial: why it failed, not only whether.

* :func:`phase_reached` -- the furthest of ``approached`` (TCP within 3 cm of the object's start
  in the plane and within 6 cm above it), ``touched``, ``grasped`` (both sensing faces on the
  object long enough to count as held), ``lifted``, ``placed``;
* :func:`expert_path_distance` -- the TCP's distance from the scripted expert's TCP path from the
  same start, at every action tick (time-aligned), with its mean over the episode and the time
  at which it first exceeds 5 cm;
* :class:`ExpertReferences` -- the expert's trace per (task, seed), computed once on a private,
  non-rendering rig and cached as ``<dir>/<task>__<seed>__<cap>s.npz``.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from hapticwam.configs import SimConfig
from hapticwam.data.events import tick_at

PHASES = ("none", "approached", "touched", "grasped", "lifted", "placed")
APPROACH_XY_M = 0.03
APPROACH_Z_M = 0.06
DIVERGE_M = 0.05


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


class ExpertReferences:
    """Expert traces per (task, seed), cached on disk (module docstring)."""

    def __init__(self, cache_dir, sim: SimConfig | None = None):
        self.dir = Path(cache_dir)
        self.sim = dataclasses.replace(sim or SimConfig(), render=False)
        self._envs: dict = {}

    def path(self, task: str, seed: int) -> Path:
        """The cache file of a start; the episode cap is in the name (a 3 s expert never places)."""
        return self.dir / f"{task}__{int(seed)}__{self.sim.episode_seconds:g}s.npz"

    def cached_success(self, task: str, seed: int) -> bool | None:
        """Whether the expert placed from this start, if its trace is cached (else None)."""
        p = self.path(task, seed)
        if not p.is_file():
            return None
        with np.load(p) as z:
            return bool(z["success"])

    def get(self, task: str, seed: int) -> dict:
        path = self.path(task, seed)
        if path.is_file():
            with np.load(path) as z:
                return {k: z[k] for k in z.files}
        from hapticwam.fileio import atomic_write
        from hapticwam.sim.env import make_env
        from hapticwam.sim.expert import expert_trace
        env = self._envs.get(task) or self._envs.setdefault(task, make_env(task, self.sim))
        tr = expert_trace(env, int(seed))
        atomic_write(path, lambda f: np.savez(f, **tr))
        return tr

    def close(self) -> None:
        for env in self._envs.values():
            env.close()
        self._envs = {}
