"""The ladder's behaviour-cloning rungs as closed-loop policies (:class:`BCPolicy`).

    policy = load_bc_policy("runs/ladder/bc_state")
    policy.reset(seed=101)
    row = policy.select_action(obs)      # (7,): replans every ``n_execute`` rows

A replan predicts one 16-row chunk from the current observation (features of
:func:`hapticwam.models.bc.obs_features`; rung 1 needs the env's privileged object pose,
``needs_privileged``), executes its first ``n_execute`` rows and replans.  Every replan leaves a
record ``{"index", "t", "wall_ms", "ee_pos", "chunk", "polyline"}`` in ``policy.records``.
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Mapping

import numpy as np

from hapticwam.data.tasks import checkpoint_tasks
from hapticwam.models.bc import BCConfig, BCNet, BCNorm, PinchHistory, feature_layout, obs_features
from hapticwam.policy.base import GripContactTrigger, PolicyBase
from hapticwam.checkpoint import load_checkpoint, load_into

KINDS = ("bc_state", "bc_image", "bc_locator")


class BCPolicy(PolicyBase):
    """Rung 1 (``bc_state``) or rung 2 (``bc_image``) behind the policy interface."""

    def __init__(self, net: BCNet, kind: str, ckpt: str | None = None, n_execute: int = 4):
        if not 1 <= n_execute <= 16:
            raise ValueError(f"BCPolicy: n_execute must be in 1..16, got {n_execute}")
        self.net, self.kind, self.ckpt, self.n_execute = net.eval(), kind, ckpt, int(n_execute)
        self.needs_privileged = bool(net.cfg.privileged or net.cfg.uses_hidden_forces)
        self._slices, i = [], 0
        for name, w, _ in feature_layout(net.cfg.privileged, net.cfg.uses_hidden_forces, net.tasks,
                                         net.cfg.touch_history):
            self._slices.append((name, slice(i, i + w)))
            i += w
        self.reset()

    def describe(self) -> dict:
        return {"kind": self.kind, "ckpt": self.ckpt,
                "config": {"n_execute": self.n_execute, "model": self.net.cfg.__dict__}}

    def reset(self, seed: int | None = None) -> None:
        super().reset(seed)
        self._plan, self._i = None, 0
        self._contact = GripContactTrigger()      # BCConfig.contact_replan
        self._replan_now = False
        self._rgb_start = None                     # the episode's first scene image (locator_frame="start")
        self._pinch = PinchHistory()               # BCConfig.touch_history, updated every tick
        self._pinch_now = np.zeros(3, np.float32)

    def _replans_next(self) -> bool:
        return self._plan is None or self._i >= self.n_execute or self._replan_now

    def image_keys(self) -> tuple[str, ...]:
        if self.net.cfg.locator_frame == "start":              # only the first frame is ever read
            return ("rgb",) if self._rgb_start is None else ()
        return ("rgb",) if self._replans_next() and (self.net.cfg.image or self.net.cfg.locator) else ()

    def select_action(self, obs: Mapping) -> np.ndarray:
        if self.net.cfg.touch_history:
            self._pinch_now = self._pinch.update_state(obs["robot_state"], obs["contact_state"])
        if self._replans_next():
            self.predict_action_chunk(obs)
        row = self._plan[self._i].copy()
        self._i += 1
        if self.net.cfg.contact_replan and self._contact.update(obs):
            self._replan_now = True                 # the next step replans, in contact
        return row

    def predict_action_chunk(self, obs: Mapping) -> np.ndarray:
        t0 = time.perf_counter()
        contact = bool(self._replan_now and self._plan is not None and self._i < self.n_execute)
        b = {"robot_state": obs["robot_state"][None], "ee_target": obs["ee_target"][None],
             "contact_state": obs["contact_state"][None], "wrench": np.asarray(obs["wrench_hist"])[-1:],
             "prev_action": obs["prev_action"][None], "task": [obs["task"]], "pinch_history": self._pinch_now[None]}
        if self.needs_privileged:
            for k in ("object_pos", "object_quat", "min_grip_n", "crush_n"):
                b[k] = np.asarray(obs[k])[None]
        rgb = None
        if self.net.cfg.image or self.net.cfg.locator:
            if self.net.cfg.locator_frame == "start":
                if self._rgb_start is None:
                    self._rgb_start = np.asarray(obs["rgb"]).copy()
                rgb = self._rgb_start[None]
            else:
                rgb = np.asarray(obs["rgb"])[None]
        feats = obs_features(b, self.net.cfg.privileged, self.net.cfg.uses_hidden_forces, self.net.tasks,
                             self.net.cfg.touch_history)
        z = (feats[0] - self.net.feat_mean.numpy()) / self.net.feat_std.numpy()
        self.monitor.check({name: z[s] for name, s in self._slices})
        chunk = self.net.predict(feats, rgb)[0]
        band = self.net.cfg.aperture_deadband_m
        ap_cmd = float(np.asarray(obs["prev_action"]).reshape(-1)[6])
        if band > 0 and np.abs(chunk[:, 6] - ap_cmd).max() < band:
            chunk[:, 6] = ap_cmd
        self._plan, self._i, self._replan_now = chunk, 0, False
        ee = np.asarray(obs["robot_state"], np.float32)[:3]
        ms = 1e3 * (time.perf_counter() - t0)
        self.replan_ms.append(ms)
        self.records.append({"index": len(self.records), "t": float(obs.get("t", float("nan"))), "wall_ms": ms,
                             "contact_replan": contact,
                             "ee_pos": ee.tolist(), "chunk": chunk.tolist(),
                             "polyline": (np.asarray(obs["ee_target"]) + np.cumsum(chunk[:, :3], 0)).tolist()})
        return chunk.copy()


def load_bc_policy(ckpt_dir, n_execute: int | None = None, **_) -> BCPolicy:
    """A ``bc_state`` / ``bc_image`` / ``bc_locator`` checkpoint -> its policy (``n_execute``: default the config's)."""
    state, config, norms, meta = load_checkpoint(ckpt_dir, KINDS)
    cfg = BCConfig(**config["model"])
    net = BCNet(cfg, BCNorm.from_dict(norms["bc"]), checkpoint_tasks(config))
    load_into(net, state, source=str(Path(ckpt_dir)))
    return BCPolicy(net, meta["kind"], ckpt=str(ckpt_dir), n_execute=n_execute or cfg.n_execute)
