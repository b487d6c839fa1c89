"""Learning-rate schedule: linear warm-up, then cosine decay (paper: 500 warm-up updates, cosine).

The factor multiplies each parameter group's own base LR (``torch.optim.lr_scheduler.LambdaLR``).
Update ``k`` (0-based; the ``k``-th ``optimizer.step()``) uses

    factor(k) = (k + 1) / warmup                                              k <  warmup
    factor(k) = m + (1 - m) * 0.5 * (1 + cos(pi * (k - warmup) / (total - warmup)))   k >= warmup

with ``m = min_ratio``: the first update already moves (factor 1 / warmup, never 0), the
first post-warm-up update has the full LR, and the factor reaches ``m`` at ``k = total``
(clamped there for any later step).
"""
from __future__ import annotations

import math

import torch


class WarmupCosine:
    """A picklable LambdaLR factor (its ``__dict__`` is what LambdaLR's state_dict stores)."""

    def __init__(self, warmup: int, total: int, min_ratio: float = 0.0):
        if total < 1:
            raise ValueError(f"schedule total steps must be >= 1, got {total}")
        if not 0 <= warmup <= total:
            raise ValueError(f"schedule warmup must be in [0, total={total}], got {warmup}")
        if not 0.0 <= min_ratio <= 1.0:
            raise ValueError(f"schedule min_ratio must be in [0, 1], got {min_ratio}")
        self.warmup, self.total, self.min_ratio = int(warmup), int(total), float(min_ratio)

    def __call__(self, k: int) -> float:
        if k < self.warmup:
            return (k + 1) / self.warmup
        span = self.total - self.warmup
        progress = min(1.0, (k - self.warmup) / span) if span > 0 else 1.0
        return self.min_ratio + (1.0 - self.min_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))


def warmup_cosine(k: int, warmup: int, total: int, min_ratio: float = 0.0) -> float:
    """The LR factor of update ``k`` (see the module docstring)."""
    return WarmupCosine(warmup, total, min_ratio)(k)


def make_scheduler(optimizer: torch.optim.Optimizer, warmup: int, total: int,
                   min_ratio: float = 0.0) -> torch.optim.lr_scheduler.LambdaLR:
    """LambdaLR with :class:`WarmupCosine`; call ``scheduler.step()`` after every ``optimizer.step()``."""
    return torch.optim.lr_scheduler.LambdaLR(optimizer, WarmupCosine(warmup, total, min_ratio))


def head_schedule(opt: torch.optim.Optimizer, total: int, warmup: int = 100) -> torch.optim.lr_scheduler.LambdaLR:
    """The small heads' schedule (BC rungs, object locator, action readout): the factor
    ``min(1, (k + 1) / warmup) * 0.5 * (1 + cos(pi * min(k, total) / total))`` -- a linear ramp
    multiplied by a cosine over the whole run (unlike :class:`WarmupCosine`, whose cosine starts
    after the warm-up)."""
    return torch.optim.lr_scheduler.LambdaLR(
        opt, lambda k: min(1.0, (k + 1) / warmup) * 0.5 * (1 + math.cos(math.pi * min(k, total) / total)))
