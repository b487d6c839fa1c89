"""Start-sensitivity probe: does a policy's first chunk follow the object?

    res = start_sensitivity(load_any_policy("runs/ladder/bc_state"), "waffles", seeds=[101, 102])
    res["slope_xy"]          # ~1 when the first chunk's end point moves with the object, ~0 when not

For each start the object is moved by ``-shift`` and ``+shift`` along x, then along y, right after
the reset (:meth:`hapticwam.sim.env.HapticEnv.shift_object`: the scene image is re-rendered, the
privileged pose moves with it), and the policy's first chunk is asked for from that observation.
The slope is the change of the chunk's summed xy displacement over the change of the object's
position, per axis.  The scripted expert's first 16 rows have a slope of about 0.9 (their 1.6 s
cover most of the approach).  Closed loop, a policy whose slope is ~0 reaches one mean grasp point
whatever the start (the ladder's *tracking* column says the same from whole trials); the probe
costs one chunk per shifted start, so it runs in seconds on any rung.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from hapticwam.configs import SimConfig, get_profile

CHUNK = 16


def first_chunk(policy, obs) -> np.ndarray:
    """``(16, 7)``: the policy's first chunk from ``obs`` (its ``predict_action_chunk`` if it has one,
    else 16 ``select_action`` calls on the same observation)."""
    if hasattr(policy, "predict_action_chunk"):
        return np.asarray(policy.predict_action_chunk(obs), np.float32)[:CHUNK]
    return np.stack([np.asarray(policy.select_action(obs), np.float32) for _ in range(CHUNK)])


def start_sensitivity(policy, task: str, seeds: Sequence[int], shift_m: float = 0.02,
                      sim: SimConfig | None = None, env=None) -> dict:
    """``{"slope_x", "slope_y", "slope_xy", "per_seed"}`` of ``policy`` on ``task`` (module docstring)."""
    from hapticwam.sim.env import make_env
    if not shift_m > 0:
        raise ValueError(f"start_sensitivity: shift_m must be > 0, got {shift_m}")
    own = env is None
    env = env or make_env(task, sim or get_profile("quick").sim)
    env.privileged_obs = bool(getattr(policy, "needs_privileged", False))
    per_seed = []
    try:
        for seed in seeds:
            slope = []
            for axis in (0, 1):
                ends = []
                for sgn in (-1.0, 1.0):
                    env.reset(seed=int(seed))
                    d = np.zeros(2)
                    d[axis] = sgn * shift_m
                    obs = env.shift_object(*d)
                    policy.reset(int(seed))
                    ends.append(first_chunk(policy, obs)[:, :2].sum(0))
                slope.append(float((ends[1][axis] - ends[0][axis]) / (2 * shift_m)))
            per_seed.append({"seed": int(seed), "slope_x": slope[0], "slope_y": slope[1]})
    finally:
        env.privileged_obs = False
        if own:
            env.close()
    sx = float(np.mean([p["slope_x"] for p in per_seed]))
    sy = float(np.mean([p["slope_y"] for p in per_seed]))
    return {"task": task, "shift_m": shift_m, "slope_x": sx, "slope_y": sy, "slope_xy": 0.5 * (sx + sy),
            "per_seed": per_seed}
