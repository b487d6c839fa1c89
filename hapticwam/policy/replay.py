"""Ladder rung 0: open-loop replay of the scripted expert's recorded rows from the same start.

If replaying what the expert issued does not place the object, the executor or the success
monitor is broken and no learner can succeed.  The expert runs once per (task, seed) on a
private, non-rendering rig (:func:`hapticwam.sim.expert.expert_trace`); its rows are then
returned one per step, and zero deltas with the last aperture after they run out.

A "checkpoint" of this kind holds no weights, only ``config.json`` (``kind: replay``) so the
evaluation harness loads it like any other policy (:func:`write_replay_checkpoint`).
"""
from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Mapping

import numpy as np
import torch

from hapticwam.configs import SimConfig
from hapticwam.policy.base import PolicyBase

KIND = "replay"


class ReplayPolicy(PolicyBase):
    kind = KIND

    def __init__(self, sim: SimConfig | None = None, ckpt: str | None = None):
        from hapticwam.sim.expert import ExpertTraces
        self.sim = dataclasses.replace(sim or SimConfig(), render=False)
        self.ckpt = ckpt
        self._traces = ExpertTraces(self.sim)
        self.reset()

    def describe(self) -> dict:
        return {"kind": KIND, "ckpt": self.ckpt, "config": {"sim": dataclasses.asdict(self.sim)}}

    def reset(self, seed: int | None = None) -> None:
        super().reset(seed)
        self.seed, self._rows, self._i = seed, None, 0

    def image_keys(self) -> tuple[str, ...]:
        return ()                                      # open-loop: reads no image

    def trace(self, task: str, seed: int) -> dict:
        """The expert's trace from (task, seed), computed once."""
        return self._traces.get(task, seed)

    def select_action(self, obs: Mapping) -> np.ndarray:
        if self._rows is None:
            if self.seed is None:
                raise ValueError("ReplayPolicy: call reset(seed) with the start seed before select_action")
            self._rows = self.trace(obs["task"], self.seed)["actions"]
            self.records.append({"index": 0, "t": float(obs.get("t", 0.0)), "wall_ms": 0.0,
                                 "rows": int(len(self._rows))})
        if self._i < len(self._rows):
            row = self._rows[self._i].copy()
        else:
            row = np.zeros(7, np.float32)
            row[6] = self._rows[-1, 6]
        self._i += 1
        return row


def write_replay_checkpoint(out_dir, sim: SimConfig | None = None) -> Path:
    from hapticwam.checkpoint import save_checkpoint
    save_checkpoint(out_dir, torch.nn.Module(), KIND, {"sim": dataclasses.asdict(sim or SimConfig())}, {})
    return Path(out_dir)


def _stored_sim(ckpt_dir) -> SimConfig:
    from hapticwam.checkpoint import read_checkpoint_config
    sim = read_checkpoint_config(ckpt_dir, KIND)["config"].get("sim", {})
    return SimConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in sim.items()})


def replay_sim(sim_or_ckpt=None) -> SimConfig:
    """The rig whose expert a replay replays: a replay checkpoint's (a path), or ``sim`` (default
    ``SimConfig()``), without ``render`` (the traces are computed on a non-rendering rig)."""
    sim = _stored_sim(sim_or_ckpt) if isinstance(sim_or_ckpt, (str, Path)) else (sim_or_ckpt or SimConfig())
    return dataclasses.replace(sim, render=False)


def load_replay_policy(ckpt_dir) -> ReplayPolicy:
    return ReplayPolicy(_stored_sim(ckpt_dir), ckpt=str(ckpt_dir))
