"""Diffusion Policy (:mod:`hapticwam.models.diffusion_policy`) behind the policy interface."""
from __future__ import annotations

import time
from typing import Mapping

import numpy as np
import torch

from hapticwam.policy.base import PolicyBase


class DPPolicy(PolicyBase):
    kind = "dp"

    def __init__(self, model, ckpt: str | None = None):
        self.model, self.ckpt = model.eval(), ckpt
        self.reset()

    def describe(self) -> dict:
        import dataclasses
        return {"kind": self.kind, "ckpt": self.ckpt, "config": {"dp": dataclasses.asdict(self.model.cfg)}}

    def reset(self, seed: int | None = None) -> None:
        super().reset(seed)
        self.model.reset(seed=None if seed is None else int(seed))

    @property
    def n_replans(self) -> int:
        return int(self.model.n_replans)

    def select_action(self, obs: Mapping) -> np.ndarray:
        n0 = self.model.n_replans
        t0 = time.perf_counter()
        a = self.model.select_action(obs)
        if self.model.n_replans != n0:
            ms = 1e3 * (time.perf_counter() - t0)
            self.replan_ms.append(ms)
            self._monitor(obs)
            self.records.append({"index": len(self.records), "t": float(obs.get("t", float("nan"))), "wall_ms": ms})
        return np.asarray(a, np.float32)

    def _monitor(self, obs: Mapping) -> None:
        """DP's inputs in its min-max units ([-1, 1] spans the training range): beyond the
        monitor's threshold means that many half-ranges outside it."""
        nz = self.model.normalizer
        with torch.no_grad():
            rs = nz.normalize("robot_state", torch.as_tensor(np.asarray(obs["robot_state"], np.float32)))
            wr = nz.normalize("wrench", torch.as_tensor(np.asarray(obs["wrench_hist"], np.float32)))
        self.monitor.check({"robot_state": rs.numpy(), "wrench_hist": wr.numpy()})


def load_dp_policy(ckpt_dir) -> DPPolicy:
    from hapticwam.models.diffusion_policy import load_dp
    return DPPolicy(load_dp(ckpt_dir), ckpt=str(ckpt_dir))
