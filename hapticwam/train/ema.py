"""Exponential moving average of a model's parameters and floating-point buffers (the deployed weights).

    ema <- d_t * ema + (1 - d_t) * theta,     d_t = decay                      (warmup=False)
                                               d_t = min(decay, (1 + n) / (10 + n))  (warmup=True)

with ``n`` the number of updates so far.  The warm-up form (as in diffusers / timm) keeps the
average from being dominated by the initial weights in short runs (the ``ci`` and ``quick``
profiles train for tens to hundreds of updates, where a fixed 0.999 would leave the EMA at
about the initialisation); it reaches the paper's 0.999 after ~9,000 updates.

Averaged: trainable parameters and floating-point buffers.  Frozen parameters and integer
buffers are copied from the model on every update (frozen ones never change, so this costs a
copy only for integer buffers).  :attr:`module` is a deep copy of the model in ``eval()`` mode
with no gradients: the EMA model that evaluation and checkpoints use.
"""
from __future__ import annotations

import copy

import torch
from torch import nn


def ema_decay_at(decay: float, num_updates: int, warmup: bool) -> float:
    """The decay used for update number ``num_updates`` (0-based)."""
    if not warmup:
        return decay
    return min(decay, (1.0 + num_updates) / (10.0 + num_updates))


class EMA:
    def __init__(self, model: nn.Module, decay: float = 0.999, warmup: bool = True):
        if not 0.0 <= decay <= 1.0:
            raise ValueError(f"EMA decay must be in [0, 1], got {decay}")
        self.decay, self.warmup = float(decay), bool(warmup)
        self.num_updates = 0
        self.module = copy.deepcopy(model).eval()
        for p in self.module.parameters():
            p.requires_grad_(False)
        params = dict(model.named_parameters())
        buffers = dict(model.named_buffers())
        self.averaged = [n for n, p in params.items() if p.requires_grad and p.is_floating_point()]
        self.averaged += [n for n, b in buffers.items() if b.is_floating_point()]
        self.copied = [n for n, b in buffers.items() if not b.is_floating_point()]
        self._check_names(model)

    def _check_names(self, model: nn.Module) -> None:
        own = dict(self.module.named_parameters()) | dict(self.module.named_buffers())
        other = dict(model.named_parameters()) | dict(model.named_buffers())
        missing = [n for n in self.averaged + self.copied if n not in own]
        if missing or set(own) != set(other):
            raise ValueError(f"EMA: the model's parameter/buffer names changed since the EMA was made "
                             f"(e.g. {sorted(set(own) ^ set(other))[:5] or missing[:5]})")

    def _pairs(self, model: nn.Module, names: list[str]):
        own = dict(self.module.named_parameters()) | dict(self.module.named_buffers())
        other = dict(model.named_parameters()) | dict(model.named_buffers())
        return [own[n] for n in names], [other[n] for n in names]

    @torch.no_grad()
    def update(self, model: nn.Module) -> float:
        """One EMA step towards ``model`` (an unwrapped module with the same structure); returns d_t."""
        d = ema_decay_at(self.decay, self.num_updates, self.warmup)
        ema, cur = self._pairs(model, self.averaged)
        if ema:
            cur = [c.detach().to(e.dtype) for e, c in zip(ema, cur)]
            torch._foreach_lerp_(ema, cur, 1.0 - d)
        dst, src = self._pairs(model, self.copied)
        for a, b in zip(dst, src):
            a.copy_(b)
        self.num_updates += 1
        return d

    @torch.no_grad()
    def copy_to(self, model: nn.Module) -> None:
        """Load the EMA weights (and every other parameter/buffer of the EMA copy) into ``model``."""
        model.load_state_dict(self.module.state_dict())

    def state_dict(self) -> dict:
        own = dict(self.module.named_parameters()) | dict(self.module.named_buffers())
        return {"decay": self.decay, "warmup": self.warmup, "num_updates": self.num_updates,
                "shadow": {n: own[n].detach().clone() for n in self.averaged}}

    @torch.no_grad()
    def load_state_dict(self, state: dict) -> None:
        shadow = state["shadow"]
        if set(shadow) != set(self.averaged):
            diff = sorted(set(shadow) ^ set(self.averaged))
            raise ValueError(f"EMA state does not match this model's averaged tensors (differing: {diff[:5]})")
        own = dict(self.module.named_parameters()) | dict(self.module.named_buffers())
        for n, v in shadow.items():
            own[n].copy_(v)
        self.decay, self.warmup = float(state["decay"]), bool(state["warmup"])
        self.num_updates = int(state["num_updates"])
