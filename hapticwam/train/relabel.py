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
"""
from __future__ import annotations

import numpy as np

from hapticwam.data.episode import Episode
from hapticwam.data.events import tick_at
from hapticwam.sim.expert import CONTACT_N, nominal_force_target
from hapticwam.sim.scene import GRIPPER_KP

RELEASE_M = 0.001      # a command this far above the measured aperture is an opening: kept
MIN_APERTURE_M = 0.005  # below this the pads press on each other, not on the object


def grip_labels(ep: Episode) -> tuple[np.ndarray, np.ndarray]:
    """``(value, relabelled)``: the episode's action rows ``(T, 7)`` with the aperture of every
    row in a grip (module docstring) replaced by the expert's command, and which rows those are."""
    a = ep.arrays
    for key in ("action/t", "action/value", "robot/t", "robot/gripper", "tactile/t", "tactile/state"):
        if key not in a:
            raise ValueError(f"{ep.name}: grip relabelling needs the {key!r} stream")
    hidden = ep.meta.get("hidden")
    if not isinstance(hidden, dict) or not {"min_grip_n", "crush_n"} <= set(hidden):
        raise ValueError(f"{ep.name}: meta.hidden must hold min_grip_n and crush_n to relabel its grip")
    t = np.asarray(a["action/t"], np.float64)
    value = np.asarray(a["action/value"], np.float32).copy()
    measured = np.asarray(a["robot/gripper"], np.float64)[np.maximum(tick_at(a["robot/t"], t), 0), 0]
    it = tick_at(a["tactile/t"], t)
    fz = np.asarray(a["tactile/state"], np.float64)[np.maximum(it, 0), :, 2]       # (T, 2) pad normal forces
    pressing = (it >= 0) & (fz.min(axis=1) > CONTACT_N) & (measured > MIN_APERTURE_M)
    relabelled = pressing & (value[:, 6] <= measured + RELEASE_M)
    f_target = nominal_force_target(float(hidden["min_grip_n"]), float(hidden["crush_n"]))
    value[relabelled, 6] = np.maximum(measured[relabelled] - f_target / GRIPPER_KP, 0.0)
    return value, relabelled


def relabelled_rows(ep: Episode) -> tuple[np.ndarray, np.ndarray]:
    """The episode's rows with the expert's grip (:func:`grip_labels`) and the loss weight ``(T, 7)``
    of each element: 1 everywhere on a successful episode; on a failed one only on the relabelled
    apertures (its arm motion and its release carry no label)."""
    labels, relabelled = grip_labels(ep)
    if ep.meta.get("outcome", {}).get("success", False):
        return labels, np.ones(labels.shape, np.float32)
    weight = np.zeros(labels.shape, np.float32)
    weight[relabelled, 6] = 1.0
    return labels, weight
