"""One policy interface for every closed-loop learner, and one loader keyed by checkpoint kind.

    policy = load_any_policy("runs/ladder/bc_state")     # or a teacher, student, dp checkpoint
    policy.reset(seed=101)
    row = policy.select_action(obs)                      # (7,) env action row per 10 Hz step
    policy.records, policy.replan_ms, policy.describe()

The contract (:class:`PolicyBase`) is LeRobot's plus what evaluation records, so the evaluation
protocol runs every learner the same way.  Every implementation lives in its own module;
:func:`load_any_policy` dispatches on the kind found in the checkpoint's ``config.json``.
"""
from __future__ import annotations

from pathlib import Path
from typing import Callable, Mapping, Sequence

import numpy as np

MONITOR_SIGMA = 5.0


class InputMonitor:
    """Counts, per named input, the replans at which some element of it lay beyond
    ``threshold`` of its training scale (``|x - mean| / scale``; the policy supplies both)."""

    def __init__(self, threshold: float = MONITOR_SIGMA):
        self.threshold = float(threshold)
        self.reset()

    def reset(self) -> None:
        self.checks = 0
        self.flags: dict[str, int] = {}
        self.max_z: dict[str, float] = {}

    def check(self, z: Mapping[str, np.ndarray]) -> None:
        """``z``: ``{input name: standardised values}`` of one replan."""
        self.checks += 1
        for name, v in z.items():
            m = float(np.nanmax(np.abs(np.asarray(v, np.float64)))) if np.size(v) else 0.0
            self.max_z[name] = max(self.max_z.get(name, 0.0), m)
            if m > self.threshold:
                self.flags[name] = self.flags.get(name, 0) + 1

    def summary(self) -> dict:
        return {"threshold_sigma": self.threshold, "replans_checked": self.checks,
                "flagged_replans": dict(sorted(self.flags.items())),
                "max_sigma": {k: round(v, 2) for k, v in sorted(self.max_z.items())},
                "n_flags": int(sum(self.flags.values()))}


class GripContactTrigger:
    """A gripper's own object detection, no touch sensing: fires once when, while closing, the
    measured aperture (``robot_state[9]``) has stopped shrinking (by less than ``stall_m`` since the
    previous step) with the commanded one (``prev_action[6]``) more than ``lag_m`` below it -- the
    fingers have met something (a Robotiq 2F-85 reports the same as its object-detection status).
    Re-armed once the command is back at or above the measured aperture (the gripper opened).
    A policy with ``contact_replan`` replans at the step after it fires, so the chunk that squeezes
    is planned from an observation in contact rather than from one before it."""

    def __init__(self, lag_m: float = 0.001, stall_m: float = 0.0002):
        self.lag_m, self.stall_m = float(lag_m), float(stall_m)
        self.reset()

    def reset(self) -> None:
        self._prev: float | None = None
        self._armed = True
        self.fired = 0

    def update(self, obs: Mapping) -> bool:
        meas = float(np.asarray(obs["robot_state"]).reshape(-1)[9])
        cmd = float(np.asarray(obs["prev_action"]).reshape(-1)[6])
        fire = False
        if self._prev is not None:
            blocked = meas - cmd > self.lag_m and self._prev - meas < self.stall_m
            if blocked and self._armed:
                fire, self._armed = True, False
                self.fired += 1
            elif cmd >= meas:
                self._armed = True
        self._prev = meas
        return fire


class PolicyBase:
    """Shared state of the interface (records, latencies, monitor); subclasses implement
    :meth:`select_action` and :meth:`describe` and call ``super().reset(seed)``.

    * ``kind`` -- the checkpoint kind (``teacher``, ``student``, ``dp``, ``bc_state``, ``bc_image``,
      ``bc_locator``, ``replay``); ``needs_privileged`` -- whether observations must carry the
      object pose (the evaluation harness then sets ``env.privileged_obs``);
    * ``reset(seed)`` -- forget the episode, reseed sampling noise;
    * ``select_action(obs) -> (7,)``;
    * ``records`` -- one JSON-able dict (or an object with ``to_dict()``) per replan;
      ``replan_ms`` -- wall-clock milliseconds per replan;
    * ``describe() -> {"kind", "ckpt", "config"}``;
    * ``monitor`` -- an :class:`InputMonitor` counting model inputs beyond a few standard
      deviations of the training data (the policy feeds it at each replan);
    * ``image_keys() -> tuple`` -- which images (``"rgb"``, ``"gel"``) the *next* ``select_action``
      call reads from its observation: the rig draws only those (``HapticEnv.image_demand``);
      the default, both on every step, is always right.
    """

    kind: str = "policy"
    ckpt: str | None = None
    needs_privileged: bool = False

    def reset(self, seed: int | None = None) -> None:
        self.records: list = []
        self.replan_ms: list[float] = []
        if not hasattr(self, "monitor"):
            self.monitor = InputMonitor()
        self.monitor.reset()

    def select_action(self, obs: Mapping) -> np.ndarray:   # pragma: no cover - interface
        raise NotImplementedError

    def describe(self) -> dict:
        return {"kind": self.kind, "ckpt": self.ckpt, "config": {}}

    def image_keys(self) -> tuple[str, ...]:
        """The images the next :meth:`select_action` reads (default: both, every step)."""
        return ("rgb", "gel")

    def record_dicts(self) -> list[dict]:
        return [r.to_dict() if hasattr(r, "to_dict") else dict(r) for r in self.records]


def _load_wam(ckpt_dir, **kw):
    from hapticwam.policy.replan import load_policy
    return load_policy(ckpt_dir, kw.get("cfg"))


def _load_dp(ckpt_dir, **kw):
    from hapticwam.policy.dp import load_dp_policy
    return load_dp_policy(ckpt_dir)


def _load_bc(ckpt_dir, **kw):
    from hapticwam.policy.bc import load_bc_policy
    return load_bc_policy(ckpt_dir, **kw)


def _load_replay(ckpt_dir, **kw):
    from hapticwam.policy.replay import load_replay_policy
    return load_replay_policy(ckpt_dir)


LOADERS: dict[str, Callable] = {"teacher": _load_wam, "student": _load_wam, "dp": _load_dp,
                                "bc_state": _load_bc, "bc_image": _load_bc, "bc_locator": _load_bc, "replay": _load_replay}


def policy_kind(ckpt_dir) -> str:
    """The ``kind`` in a checkpoint directory's ``config.json``."""
    from hapticwam.checkpoint import read_checkpoint_config
    return read_checkpoint_config(ckpt_dir)["kind"]


def load_any_policy(ckpt_dir, kinds: Sequence[str] | None = None, **kw):
    """The policy of a checkpoint directory, whatever its kind (``kinds``: the ones accepted)."""
    kind = policy_kind(ckpt_dir)
    allowed = tuple(kinds) if kinds is not None else tuple(LOADERS)
    if kind not in LOADERS or kind not in allowed:
        from hapticwam.checkpoint import CheckpointError
        raise CheckpointError(f"{Path(ckpt_dir) / 'config.json'}: a {kind!r} checkpoint is not a policy this can run; "
                         f"expected one of {allowed}")
    return LOADERS[kind](ckpt_dir, **kw)
