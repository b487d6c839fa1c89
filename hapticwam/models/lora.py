"""Low-rank adaptation (LoRA, Hu et al. 2021) with one entry point, :func:`apply_lora`.

``apply_lora(module)`` freezes every parameter already in ``module`` and replaces each
``nn.Linear`` submodule whose attribute name is in ``targets`` by a :class:`LoRALinear`:

    y = W x + b + (alpha / r) * B (A x),    A (r, in) Kaiming-uniform, B (out, r) zeros

so the adapted module computes exactly the same function right after wrapping; only A and B
train.  Without autograd (inference) the forward is one matmul with the merged weight
(:attr:`LoRALinear.merge_at_inference`, the replan-latency path).  The default targets are the
linear layers of :mod:`hapticwam.models.dit`: self-attention ``qkv``/``proj``, cross-attention
``q``/``kv``/``proj`` and MLP ``fc1``/``fc2`` (adaLN modulation, embeddings and the final layer stay frozen).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

DIT_TARGETS = ("qkv", "proj", "q", "kv", "fc1", "fc2")


class LoRALinear(nn.Module):
    def __init__(self, base: nn.Linear, rank: int = 16, alpha: float = 16.0):
        super().__init__()
        if not isinstance(base, nn.Linear):
            raise TypeError(f"LoRALinear wraps nn.Linear, got {type(base).__name__}")
        if rank < 1:
            raise ValueError(f"LoRA rank must be >= 1, got {rank}")
        self.base = base
        self.rank, self.alpha, self.scaling = rank, alpha, alpha / rank
        p = base.weight
        self.lora_A = nn.Parameter(torch.empty(rank, base.in_features, dtype=p.dtype, device=p.device))
        self.lora_B = nn.Parameter(torch.zeros(base.out_features, rank, dtype=p.dtype, device=p.device))
        nn.init.kaiming_uniform_(self.lora_A, a=math.sqrt(5))
        self._merged: tuple | None = None          # (tensors, versions, merged weight), see merged_weight()
        # inference (no autograd) uses the merged weight ``W + (alpha / r) B A``; False: the
        # two-path forward (the reference ``python -m hapticwam.bench replan`` times)
        self.merge_at_inference = True

    @property
    def in_features(self) -> int:
        return self.base.in_features

    @property
    def out_features(self) -> int:
        return self.base.out_features

    @property
    def weight(self) -> torch.Tensor:  # the frozen base weight, for code that inspects it
        return self.base.weight

    def delta_weight(self) -> torch.Tensor:  # (out, in)
        return self.scaling * self.lora_B @ self.lora_A

    def merged_weight(self) -> torch.Tensor:
        """``W + (alpha / r) B A`` (out, in), cached until any of the three tensors changes
        (their version counters; in-place EMA updates and ``load_state_dict`` bump them) or is
        replaced (the cache holds the tensors, so a freed tensor's recycled id cannot match)."""
        tensors = (self.lora_A, self.lora_B, self.base.weight)
        # device / dtype too: Module.to() swaps .data without bumping the version
        versions = tuple((t._version, t.device, t.dtype) for t in tensors)
        hit = self._merged
        if hit is None or hit[1] != versions or not all(a is b for a, b in zip(hit[0], tensors)):
            with torch.no_grad():
                merged = self.base.weight + self.delta_weight().to(self.base.weight.dtype)
            self._merged = hit = (tensors, versions, merged)
        return hit[2]

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (..., in) -> (..., out)
        if self.merge_at_inference and not torch.is_grad_enabled():     # inference: one merged matmul
            return F.linear(x, self.merged_weight(), self.base.bias)
        return self.base(x) + self.scaling * ((x @ self.lora_A.t()) @ self.lora_B.t())

    def extra_repr(self) -> str:
        return f"rank={self.rank}, alpha={self.alpha}"


@dataclass
class LoRAReport:
    trainable: int                         # parameters with requires_grad after wrapping (LoRA A, B)
    total: int                             # all parameters of the module, LoRA included
    wrapped: list[str] = field(default_factory=list)   # qualified names of the wrapped linears

    @property
    def frozen(self) -> int:
        return self.total - self.trainable


def apply_lora(module: nn.Module, rank: int = 16, alpha: float = 16.0,
               targets: tuple[str, ...] = DIT_TARGETS) -> LoRAReport:
    """Freeze ``module`` and wrap its ``nn.Linear`` children named in ``targets`` (in place)."""
    for p in module.parameters():
        p.requires_grad_(False)
    targets = tuple(targets)
    found = [(name, parent, attr) for name, parent in module.named_modules()
             for attr, child in parent.named_children()
             if attr in targets and isinstance(child, nn.Linear)]
    if not found:
        raise ValueError(f"apply_lora found no nn.Linear named one of {targets} in {type(module).__name__}")
    wrapped = []
    for name, parent, attr in found:
        setattr(parent, attr, LoRALinear(getattr(parent, attr), rank=rank, alpha=alpha))
        wrapped.append(f"{name}.{attr}" if name else attr)
    trainable = sum(p.numel() for p in module.parameters() if p.requires_grad)
    total = sum(p.numel() for p in module.parameters())
    return LoRAReport(trainable=trainable, total=total, wrapped=wrapped)


@torch.no_grad()
def merge_lora_(module: nn.Module) -> int:
    """Fold every LoRA adapter of a FROZEN ``module`` into its base linear (``W += (α/r) B A``, the
    weight :meth:`LoRALinear.merged_weight` computes) and put the plain ``nn.Linear`` back in its
    place; returns how many were merged.  The function is unchanged up to float rounding, and each
    pass skips the two low-rank matmuls (measured: HID step at batch 8, DiT "tiny", 1 thread,
    4.24 s -> 3.52 s).  In place: merge a ``copy.deepcopy`` to keep the original trainable."""
    n = 0
    for parent in list(module.modules()):
        for attr, child in list(parent.named_children()):
            if isinstance(child, LoRALinear):
                child.base.weight += child.delta_weight().to(child.base.weight.dtype)
                setattr(parent, attr, child.base)
                n += 1
    return n


def set_merge_at_inference(module: nn.Module, merge: bool) -> int:
    """Set :attr:`LoRALinear.merge_at_inference` on every adapter of ``module``; returns how many."""
    adapters = [m for m in module.modules() if isinstance(m, LoRALinear)]
    for m in adapters:
        m.merge_at_inference = bool(merge)
    return len(adapters)


def lora_parameters(module: nn.Module) -> list[nn.Parameter]:
    """The LoRA A/B parameters of ``module`` (for an optimizer group)."""
    return [p for m in module.modules() if isinstance(m, LoRALinear) for p in (m.lora_A, m.lora_B)]
