"""Contact events {none, onset, hold, slip, release} derived by thresholds, no manual labels.

A finger is *in contact* at time ``t`` when its resultant normal force ``fz``
(``tactile/state`` column 2) at the latest tactile tick at or before ``t`` is at least
``cfg.contact_force_n``; the gripper is in contact when either finger is.  The event
between two grid times ``t_prev < t``:

* ``none``    no contact at ``t_prev`` nor at ``t``
* ``onset``   no contact at ``t_prev``, contact at ``t``
* ``release`` contact at ``t_prev``, none at ``t``
* ``slip``    contact at both and the largest slip score (column 9, either finger) on the
  tactile ticks in ``(t_prev, t]`` exceeds ``cfg.slip_threshold``
* ``hold``    contact at both otherwise

Event ids are indices into :data:`hapticwam.data.schema.EVENTS`.
"""
from __future__ import annotations

import numpy as np

from hapticwam.configs import WindowConfig
from hapticwam.data import schema
from hapticwam.data.episode import Episode

NONE, ONSET, HOLD, SLIP, RELEASE = (schema.EVENTS.index(e) for e in ("none", "onset", "hold", "slip", "release"))
FZ_COL = schema.CONTACT_STATE.index("fz")
SLIP_COL = schema.CONTACT_STATE.index("slip")
TIME_EPS = 1e-6   # a tick within this many seconds after t counts as "at or before t"


def tick_at(t_ticks: np.ndarray, t) -> np.ndarray:
    """Index of the latest tick ``<= t`` (``-1`` before the first tick); ``t`` scalar or array."""
    return np.searchsorted(t_ticks, np.asarray(t, np.float64) + TIME_EPS, side="right") - 1


def contact_flags(state: np.ndarray, cfg: WindowConfig) -> np.ndarray:
    """Per tactile tick: either finger's fz >= threshold.  ``state`` (T, 2, 11) -> (T,) bool."""
    return (state[:, :, FZ_COL] >= cfg.contact_force_n).any(axis=1)


def events_on_grid(t_ticks: np.ndarray, state: np.ndarray, grid: np.ndarray, cfg: WindowConfig) -> np.ndarray:
    """Events between consecutive grid times: ``grid`` (G,) increasing -> (G - 1,) int64 ids.

    ``t_ticks`` (T,) tactile timestamps, ``state`` (T, 2, 11) tactile/state.
    """
    grid = np.asarray(grid, np.float64)
    flags = contact_flags(state, cfg)
    slip = state[:, :, SLIP_COL].max(axis=1)                              # (T,)
    idx = tick_at(t_ticks, grid)                                         # (G,)
    contact = np.where(idx >= 0, flags[np.maximum(idx, 0)], False)       # (G,)
    out = np.empty(len(grid) - 1, np.int64)
    for j in range(len(grid) - 1):
        a, b = contact[j], contact[j + 1]
        if not a and not b:
            out[j] = NONE
        elif not a:
            out[j] = ONSET
        elif not b:
            out[j] = RELEASE
        else:
            lo, hi = idx[j] + 1, idx[j + 1] + 1                        # ticks in (grid[j], grid[j+1]]
            s = slip[lo:hi].max() if hi > lo else slip[idx[j + 1]]
            out[j] = SLIP if s > cfg.slip_threshold else HOLD
    return out


def _tactile(episode: Episode) -> tuple[np.ndarray, np.ndarray]:
    episode.times("tactile")        # raises EpisodeError naming the episode when tactile is absent
    return episode.arrays["tactile/t"], episode.arrays["tactile/state"]


def contact_at(episode: Episode, t: float, cfg: WindowConfig) -> bool:
    """Whether either finger is in contact at time ``t`` (latest tactile tick ``<= t``)."""
    tt, state = _tactile(episode)
    i = int(tick_at(tt, t))
    return bool(i >= 0 and contact_flags(state[i:i + 1], cfg)[0])


def event_between(episode: Episode, t_prev: float, t: float, cfg: WindowConfig) -> int:
    """The event id between ``t_prev`` and ``t`` (``t_prev < t``); see the module docstring."""
    if not t > t_prev:
        raise ValueError(f"event_between: need t_prev < t, got t_prev={t_prev}, t={t}")
    tt, state = _tactile(episode)
    return int(events_on_grid(tt, state, np.array([t_prev, t]), cfg)[0])


def event_timeline(episode: Episode, cfg: WindowConfig, step: float = 1.0) -> dict[str, np.ndarray]:
    """Events on a grid ``0, step, 2 step, ...`` over the whole episode (for notebooks).

    Returns ``{"t": (G,) grid times, "event": (G - 1,) ids between consecutive grid times,
    "contact": (G,) bool, "names": list of event names}``; ``event[j]`` belongs to
    ``(t[j], t[j + 1]]``.
    """
    if step <= 0:
        raise ValueError(f"event_timeline: step must be > 0, got {step}")
    tt, state = _tactile(episode)
    grid = np.arange(0.0, episode.duration + 1e-9, step)
    ev = events_on_grid(tt, state, grid, cfg)
    idx = tick_at(tt, grid)
    contact = np.where(idx >= 0, contact_flags(state, cfg)[np.maximum(idx, 0)], False)
    return {"t": grid, "event": ev, "contact": contact, "names": [schema.EVENTS[e] for e in ev]}
