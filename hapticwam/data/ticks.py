"""Dense per-action-tick samples of an episode: what a policy saw at each 10 Hz tick and the
chunk the demonstrator issued from there (the ladder's behaviour-cloning data).

    s = tick_samples(load_episode(path), n_actions=16)
    s["robot_state"].shape   # (T, 16): one row per recorded action tick

Wrench, tactile and RGB are the latest samples strictly *before* each tick, as the env's
observation after ``step`` carries them (``hapticwam.sim.env``), so a policy trained on these
samples sees in closed loop what it saw in training.
"""
from __future__ import annotations

import numpy as np

from hapticwam.data import schema
from hapticwam.data.episode import Episode
from hapticwam.data.events import tick_at


def _at(t_stream: np.ndarray, values: np.ndarray, t: np.ndarray) -> np.ndarray:
    return values[np.clip(tick_at(t_stream, t), 0, len(t_stream) - 1)]


def _before(t_stream: np.ndarray, values: np.ndarray, t: np.ndarray) -> np.ndarray:
    """The latest sample strictly before ``t``: in the env a stream due at the very instant of an
    observation is sampled at the start of the next physics step, after the policy has acted."""
    return _at(t_stream, values, t - 0.5 * schema.PHYSICS_DT)


def action_chunks(rows: np.ndarray, n_actions: int = 16) -> np.ndarray:
    """(T, 7) action rows -> (T, N, 7): the rows issued at t_i .. t_{i+N-1}; past the end zero
    deltas and the last aperture (:func:`tick_samples`'s ``actions``)."""
    T = len(rows)
    idx = np.arange(T)[:, None] + np.arange(n_actions)[None]       # (T, N)
    chunk = rows[np.minimum(idx, T - 1)].copy()
    past = idx >= T
    chunk[past, :6] = 0.0
    chunk[past, 6] = rows[-1, 6]
    return chunk


def tick_samples(ep: Episode, n_actions: int = 16, with_rgb: bool = True) -> dict[str, np.ndarray]:
    """Per-action-tick samples of ``ep``: at action tick ``t_i`` (the time the i-th row was issued),
    with "at t" the latest sample at or before t as in :mod:`hapticwam.data.windows` and "< t" the
    latest strictly before (a sample due at ``t_i`` itself is taken after the env's observation):

    ===============  ==================  ====================================================
    key              shape, dtype        content
    ===============  ==================  ====================================================
    t                (T,) float64        t_i
    robot_state      (T, 16) float32     robot/state at t_i
    ee_target        (T, 3) float32      robot/target_pos < t_i (the commanded TCP target)
    wrench           (T, 6) float32      wrench/est < t_i
    contact_state    (T, 2, 11) float32  tactile/state < t_i (NaN CoP kept; zeros without tactile)
    prev_action      (T, 7) float32      the row issued at t_{i-1} (before the first: zero deltas
                                         and the first row's aperture, as the env reports)
    object_pos       (T, 3) float32      object/pos at t_i (privileged)
    object_quat      (T, 4) float32      object/quat at t_i (privileged)
    min_grip_n       (T,) float32        the hidden physics' holding force (meta; privileged)
    crush_n          (T,) float32        and crushing force (N)
    rgb              (T, H, W, 3) uint8  rgb/frames < t_i (only if the episode has rgb)
    rgb_start        (T, H, W, 3) uint8  the episode's first frame (a read-only broadcast view)
    actions          (T, N, 7) float32   rows issued at t_i .. t_{i+N-1}; past the end: zero
                                         deltas and the last aperture
    ===============  ==================  ====================================================
    """
    a = ep.arrays
    t = a["action/t"].astype(np.float64)
    acts = a["action/value"].astype(np.float32)                     # (T, 7)
    T = len(t)
    out = {"t": t,
           "robot_state": _at(a["robot/t"], a["robot/state"], t).astype(np.float32),
           "ee_target": _before(a["robot/t"], a["robot/target_pos"], t).astype(np.float32),
           "wrench": _before(a["wrench/t"], a["wrench/est"], t).astype(np.float32),
           "object_pos": _at(a["object/t"], a["object/pos"], t).astype(np.float32),
           "object_quat": _at(a["object/t"], a["object/quat"], t).astype(np.float32)}
    if ep.has("tactile"):
        out["contact_state"] = _before(a["tactile/t"], a["tactile/state"], t).astype(np.float32)
    else:
        out["contact_state"] = np.zeros((T, schema.N_FINGERS, schema.N_CONTACT_STATE), np.float32)
    prev = np.zeros_like(acts)
    prev[1:] = acts[:-1]
    prev[0, 6] = acts[0, 6]
    out["prev_action"] = prev
    out["actions"] = action_chunks(acts, n_actions)
    hidden = ep.meta.get("hidden") or {}
    for k in ("min_grip_n", "crush_n"):
        out[k] = np.full(T, float(hidden.get(k, np.nan)), np.float32)
    if with_rgb and ep.has("rgb"):
        out["rgb"] = _before(a["rgb/t"], a["rgb/frames"], t)
        out["rgb_start"] = np.broadcast_to(a["rgb/frames"][0], out["rgb"].shape)   # the object at rest
    return out
