"""Contact readout heads and the contact losses (paper Eqs. heads, uncertainty-head,
contact-residual, contact-loss and the event/band/uncertainty terms of Eq. teacher-loss).

Heads read the contact-frame hidden states ``h^c`` ``(B, J=3, T, width)`` (T tokens per frame):
``ψ_e`` gives event logits ``(B, J, 5)``, ``ψ_σ`` gives ``log σ`` per output group
``(B, J, 7)`` in the order of ``contact_codec.GROUPS`` (displacement, normal_force, mask, cop,
slip, tip_wrench, arm_wrench).  Both layer-normalise, mean-pool the T tokens and apply a
two-layer MLP; ``ψ_σ``'s last layer is zero-initialised (σ = 1 at the start).

Every loss reduces to the mean over valid (sample, step) pairs: ``valid_mask`` is ``(B,)`` or
``(B, J)`` (e.g. ``has_tactile``); masked pairs contribute neither value nor gradient, even
when their inputs hold NaN.
"""
from __future__ import annotations

from typing import Sequence

import torch
import torch.nn as nn
import torch.nn.functional as F

from hapticwam.data import schema
from hapticwam.models.contact_codec import N_GROUPS, ContactCodec, CH_EVENT, split_groups

_BAND_CODEC = ContactCodec()   # the event band layout does not depend on the scales


class _PooledHead(nn.Module):
    """``(B, J, T, width) -> (B, J, n_out)``: LayerNorm, mean over T, MLP."""

    def __init__(self, width: int, n_out: int, hidden: int | None = None, zero_init: bool = False):
        super().__init__()
        hidden = hidden or width
        self.norm = nn.LayerNorm(width)
        self.mlp = nn.Sequential(nn.Linear(width, hidden), nn.GELU(), nn.Linear(hidden, n_out))
        if zero_init:
            nn.init.zeros_(self.mlp[-1].weight)
            nn.init.zeros_(self.mlp[-1].bias)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return self.mlp(self.norm(h).mean(-2))                     # (B, J, n_out)


class EventHead(_PooledHead):
    """ψ_e: ``h^c (B, J, T, width) -> event logits (B, J, 5)``; softmax gives p̂."""

    def __init__(self, width: int, hidden: int | None = None):
        super().__init__(width, schema.N_EVENTS, hidden)


class UncertaintyHead(_PooledHead):
    """ψ_σ: ``h^c (B, J, T, width) -> log σ (B, J, 7)``, zero at initialisation."""

    def __init__(self, width: int, hidden: int | None = None):
        super().__init__(width, N_GROUPS, hidden, zero_init=True)


class ContactHeads(nn.Module):
    """Both readout heads: ``h^c (B, J, T, width) -> (event_logits (B,J,5), log_sigma (B,J,7))``."""

    def __init__(self, width: int, hidden: int | None = None):
        super().__init__()
        self.event = EventHead(width, hidden)
        self.sigma = UncertaintyHead(width, hidden)

    def forward(self, h_contact: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.event(h_contact), self.sigma(h_contact)


def _pair_mask(valid_mask: torch.Tensor | None, B: int, J: int, like: torch.Tensor) -> torch.Tensor:
    """``None``, ``(B,)`` or ``(B, J)`` -> float ``(B, J)``."""
    if valid_mask is None:
        return torch.ones(B, J, dtype=like.dtype, device=like.device)
    m = valid_mask.to(dtype=like.dtype, device=like.device)
    return (m[:, None] if m.ndim == 1 else m).expand(B, J)


def _masked_mean(per_pair: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of ``(B, J)`` over the valid pairs (0 when none is valid)."""
    return (per_pair * mask).sum() / mask.sum().clamp(min=1.0)


def _select(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Zero ``x (B, J, ...)`` on masked pairs before any arithmetic, so that garbage (even NaN)
    there reaches neither the loss nor any gradient."""
    m = (mask > 0).reshape(*mask.shape, *([1] * (x.ndim - 2)))
    return torch.where(m, x, torch.zeros((), dtype=x.dtype, device=x.device))


def _groups(x: torch.Tensor | Sequence[torch.Tensor]) -> list[torch.Tensor]:
    return split_groups(x) if isinstance(x, torch.Tensor) else list(x)


def group_residuals(x0_hat_groups: torch.Tensor | Sequence[torch.Tensor],
                    x0_groups: torch.Tensor | Sequence[torch.Tensor],
                    normalize: bool = False) -> torch.Tensor:
    """d_m (Eq. contact-residual): ``(B, J, 7)`` squared L2 error per group (mean instead of
    sum over the group's values when ``normalize``).  Groups are seven ``(B, J, n_m)`` tensors
    or packed frames ``(B, J, 16, 8, 8)`` split by ``contact_codec.group_masks()``."""
    hat, ref = _groups(x0_hat_groups), _groups(x0_groups)
    if len(hat) != N_GROUPS or len(ref) != N_GROUPS:
        raise ValueError(f"expected {N_GROUPS} groups, got {len(hat)} and {len(ref)}")
    red = (lambda e: e.mean(-1)) if normalize else (lambda e: e.sum(-1))
    return torch.stack([red((h - r) ** 2) for h, r in zip(hat, ref)], -1)


def heteroscedastic_contact_loss(x0_hat_groups: torch.Tensor | Sequence[torch.Tensor],
                                 x0_groups: torch.Tensor | Sequence[torch.Tensor],
                                 log_sigma: torch.Tensor, nu: float = 0.5,
                                 valid_mask: torch.Tensor | None = None,
                                 normalize: bool = False) -> torch.Tensor:
    """L_con (Eq. contact-loss) = Σ_m (d_m σ_m^-2 + log σ_m^2) · sg[σ_m^2]^ν, summed over the
    7 groups and averaged over valid (sample, step) pairs.  ``log_sigma``: ``(B, J, 7)``."""
    mask = _pair_mask(valid_mask, *log_sigma.shape[:2], log_sigma)         # (B, J)
    hat = [_select(x, mask) for x in _groups(x0_hat_groups)]
    ref = [_select(x, mask) for x in _groups(x0_groups)]
    d = group_residuals(hat, ref, normalize)                               # (B, J, 7)
    log_var = 2.0 * _select(log_sigma, mask)                               # log σ^2
    weight = torch.exp(nu * log_var.detach())                              # sg[σ^2]^ν
    per_pair = ((d * torch.exp(-log_var) + log_var) * weight).sum(-1)      # (B, J)
    return _masked_mean(per_pair, mask)


def event_loss(event_logits: torch.Tensor, event: torch.Tensor,
               valid_mask: torch.Tensor | None = None) -> torch.Tensor:
    """Cross-entropy of ψ_e's logits ``(B, J, 5)`` against the events ``(B, J)`` int64."""
    B, J = event.shape
    mask = _pair_mask(valid_mask, B, J, event_logits)
    ce = F.cross_entropy(_select(event_logits, mask).reshape(B * J, -1), event.reshape(-1).long(),
                         reduction="none").reshape(B, J)
    return _masked_mean(ce, mask)


def band_loss(frames_hat: torch.Tensor, event: torch.Tensor,
              valid_mask: torch.Tensor | None = None) -> torch.Tensor:
    """Mean squared error between the predicted event channel of ``x̂_0`` ``(B, J, 16, 8, 8)``
    and the one-hot band of ``event`` ``(B, J)`` (all 64 cells, unused ones target 0)."""
    mask = _pair_mask(valid_mask, *event.shape, frames_hat)
    target = _BAND_CODEC.pack_events(event.long()).to(frames_hat.dtype)   # (B, J, 8, 8)
    band = _select(frames_hat[:, :, CH_EVENT], mask)                       # (B, J, 8, 8)
    mse = ((band - _select(target, mask)) ** 2).mean((-2, -1))             # (B, J)
    return _masked_mean(mse, mask)


def uncertainty_reg(log_sigma: torch.Tensor, valid_mask: torch.Tensor | None = None) -> torch.Tensor:
    """||log σ||^2 over the 7 groups ``(B, J, 7)``, averaged over valid (sample, step) pairs."""
    mask = _pair_mask(valid_mask, *log_sigma.shape[:2], log_sigma)
    per_pair = (_select(log_sigma, mask) ** 2).sum(-1)                     # (B, J)
    return _masked_mean(per_pair, mask)


def hid_step_weights(event_logits: torch.Tensor, log_sigma: torch.Tensor,
                     eta: float = 4.0, rho: float = 1.0) -> torch.Tensor:
    """HID per-step weight ω_j (Eq. hid-w) from the teacher's heads, ``(B, J)``:
    ``(1 + η (1 - p̂[none])) exp(-σ̄ / ρ)`` with σ̄ the mean of σ_m over the 7 groups.
    ``event_logits (B, J, 5)``, ``log_sigma (B, J, 7)``; no gradients flow (teacher targets)."""
    p_none = event_logits.detach().softmax(-1)[..., 0]                     # (B, J)
    sigma_bar = log_sigma.detach().exp().mean(-1)                          # (B, J)
    return (1 + eta * (1 - p_none)) * torch.exp(-sigma_bar / rho)
