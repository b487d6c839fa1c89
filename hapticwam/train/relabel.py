"""DAgger-style relabelling of a rollout's gripper rows by the scripted expert's grip rule.

    value, relabelled = grip_labels(episode)     # (T, 7) rows, (T,) bool
    hapticwam train-readout ... --rollouts runs/roll_teacher --set readout.relabel_rollouts=true

Beyond the paper (its data loop keeps a rollout's own rows and drops the failed ones).  A policy
cloned from demonstrations squeezes as the demonstrators did *on average*; in closed loop it meets
grips the demonstrations never show (a pinch past the object's crush force, or one too light to
lift it) and has no label for them.  Here every action row of a rollout issued while both pads
press on the object and the policy is not opening the gripper (its command at most
``RELEASE_M`` above the measured aperture: a release is kept as the policy issued it) gets the
aperture the expert's rule asks for at that state: the measured aperture less the expert's force
target over the gripper servo's stiffness, the command whose steady pinch is that target
(``pinch = GRIPPER_KP * (measured - commanded)``, exact on the rig).  The target is the expert's
own (:func:`hapticwam.sim.expert.nominal_force_target` of the episode's recorded hidden physics):
privileged, as a DAgger expert is; the policy never reads it.

The rule relabels a grip's *target*, row by row, at the state the rollout reached, and a policy
that replans whole chunks learns its closing *pace* from the rollout's own rows: it closes into the
object three to five times as fast as the expert (README, *Session 21*), so its pinch reads its own
motion and its peak overshoots the target.  :func:`pace_chunks` (``pace=True``) relabels the pace
of every chunk too: no chunk closes faster than the expert's rule would from the chunk's own start
(``FREE_STEP_M`` per row while more than ``NEAR_M`` open of the object's width, ``NEAR_STEP_M``
within it, ``PINCH_STEP_M`` once past the width: the expert's fast and slow free closing and the
cap of its proportional squeeze, :class:`hapticwam.sim.expert.ScriptedExpert`).
"""
from __future__ import annotations

import numpy as np

from hapticwam.data.episode import Episode
from hapticwam.data.events import tick_at
from hapticwam.data.tasks import get_task
from hapticwam.sim.expert import CONTACT_N, nominal_force_target
from hapticwam.sim.scene import GRIPPER_KP

RELEASE_M = 0.001      # a command this far above the measured aperture is an opening: kept
MIN_APERTURE_M = 0.005  # below this the pads press on each other, not on the object
FREE_STEP_M = 0.004     # the expert's free closing per row, far from the object
NEAR_M = 0.003          # ... and within this of the object's width:
NEAR_STEP_M = 0.0006
PINCH_STEP_M = 0.0015   # the cap of its proportional squeeze per row


def grip_labels(ep: Episode, fixed_squeeze_m: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(value, relabelled)``: the episode's action rows ``(T, 7)`` with the aperture of every
    row in a grip (module docstring) replaced by the expert's command, and which rows those are.
    ``fixed_squeeze_m``: the demonstrator grips at a fixed aperture instead
    (``CollectConfig.fixed_squeeze_mm``, :class:`~hapticwam.sim.expert.ScriptedExpert`'s
    ``fixed_squeeze``): its command in a grip is the object's grip width less the squeeze, whatever
    the hidden physics."""
    a = ep.arrays
    for key in ("action/t", "action/value", "robot/t", "robot/gripper", "tactile/t", "tactile/state"):
        if key not in a:
            raise ValueError(f"{ep.name}: grip relabelling needs the {key!r} stream")
    hidden = ep.meta.get("hidden")
    if fixed_squeeze_m is None and (not isinstance(hidden, dict) or not {"min_grip_n", "crush_n"} <= set(hidden)):
        raise ValueError(f"{ep.name}: meta.hidden must hold min_grip_n and crush_n to relabel its grip")
    t = np.asarray(a["action/t"], np.float64)
    value = np.asarray(a["action/value"], np.float32).copy()
    measured = np.asarray(a["robot/gripper"], np.float64)[np.maximum(tick_at(a["robot/t"], t), 0), 0]
    it = tick_at(a["tactile/t"], t)
    fz = np.asarray(a["tactile/state"], np.float64)[np.maximum(it, 0), :, 2]       # (T, 2) pad normal forces
    pressing = (it >= 0) & (fz.min(axis=1) > CONTACT_N) & (measured > MIN_APERTURE_M)
    relabelled = pressing & (value[:, 6] <= measured + RELEASE_M)
    if fixed_squeeze_m is not None:
        value[relabelled, 6] = max(get_task(ep.meta["task"]).grip_width - float(fixed_squeeze_m), 0.0)
        return value, relabelled
    f_target = nominal_force_target(float(hidden["min_grip_n"]), float(hidden["crush_n"]))
    value[relabelled, 6] = np.maximum(measured[relabelled] - f_target / GRIPPER_KP, 0.0)
    return value, relabelled


def demonstrator_squeeze(manifest: dict) -> dict[str, float]:
    """A dataset manifest's fixed-grip demonstrator, per task: the squeeze (m) of
    ``CollectConfig.fixed_squeeze_mm`` (empty: the force-aware expert for every task).  Rollouts of a
    policy cloned from that dataset are relabelled by the same rule (:func:`relabelled_rows`)."""
    collect = (manifest.get("config") or {}).get("collect") or {}
    return {str(k): 1e-3 * float(v) for k, v in dict(collect.get("fixed_squeeze_mm") or {}).items()}


def pace_chunks(aperture: np.ndarray, width: float) -> tuple[np.ndarray, np.ndarray]:
    """``(paced, changed)`` of action chunks' commanded apertures ``(T, N)``: each chunk's row ``j``
    raised to at least row ``j - 1`` of the paced chunk less the expert's step at that aperture
    (module docstring; ``width``: the object's, m), so that a chunk opens and closes slowly where it
    did but never closes faster than the expert; row 0 is kept.  ``changed`` ``(T, N)`` bool: the
    rows raised."""
    ap = np.asarray(aperture, np.float64)
    if ap.ndim != 2:
        raise ValueError(f"pace_chunks: aperture must be (T, N) chunks, got shape {ap.shape}")
    if not np.isfinite(width) or width <= 0:
        raise ValueError(f"pace_chunks: width must be a positive object width in m, got {width!r}")
    out = ap.copy()
    for j in range(1, ap.shape[1]):
        prev = out[:, j - 1]
        step = np.where(prev > width + NEAR_M, FREE_STEP_M, np.where(prev > width, NEAR_STEP_M, PINCH_STEP_M))
        out[:, j] = np.maximum(ap[:, j], prev - step)
    changed = out > ap + 1e-6                 # a micrometre: float32 rows are not raised
    return out.astype(np.float32), changed


def paced_chunks(ep: Episode, chunks: np.ndarray, weight: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The episode's relabelled action chunks ``(T, N, 7)`` (of :func:`relabelled_rows`) with their
    apertures paced (:func:`pace_chunks`, the episode task's grip width), and their loss weights
    ``(T, N, 7)`` with 1 on every aperture the pacing raised."""
    chunks, weight = chunks.copy(), weight.copy()
    chunks[..., 6], changed = pace_chunks(chunks[..., 6], get_task(ep.meta["task"]).grip_width)
    weight[..., 6] = np.where(changed, 1.0, weight[..., 6])
    return chunks, weight


def relabelled_rows(ep: Episode, squeeze: dict[str, float] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The episode's rows with the expert's grip (:func:`grip_labels`; ``squeeze``: per task the fixed
    grip of the demonstrator, :func:`demonstrator_squeeze`) and the loss weight ``(T, 7)`` of each
    element: 1 everywhere on a successful episode; on a failed one only on the relabelled apertures
    (its arm motion and its release carry no label)."""
    labels, relabelled = grip_labels(ep, (squeeze or {}).get(ep.meta["task"]))
    if ep.meta.get("outcome", {}).get("success", False):
        return labels, np.ones(labels.shape, np.float32)
    weight = np.zeros(labels.shape, np.float32)
    weight[relabelled, 6] = 1.0
    return labels, weight
