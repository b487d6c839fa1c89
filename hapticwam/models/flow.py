"""Rectified flow (paper Eqs. flow, flow-target, flow-prediction), as a stateless scheduler.

    x_tau = (1 - tau) x0 + tau eps          tau in [0, 1]; tau = 0 is data, tau = 1 is noise
    v*    = eps - x0                         the velocity the network regresses
    x0^   = x_tau - tau v                    the denoised estimate

Sampling integrates dx/dtau = v from tau = 1 (pure noise) down to tau = 0 with Euler steps.
The class holds only the training noise-level distribution; it keeps no state between calls,
so one instance can be shared by the teacher, the student and the backbone pretraining.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import torch

TAU_DISTS = ("uniform", "logit_normal")


def _expand(tau: torch.Tensor | float, x: torch.Tensor) -> torch.Tensor:
    """Broadcast ``tau`` of shape (), (B,) or (B, F) against ``x`` of shape (B, F, ...) / (B, ...)."""
    tau = torch.as_tensor(tau, dtype=x.dtype, device=x.device)
    if tau.dim() > x.dim():
        raise ValueError(f"tau has shape {tuple(tau.shape)}, more dims than x {tuple(x.shape)}")
    if tau.dim() > 0 and tuple(tau.shape) != tuple(x.shape[: tau.dim()]):
        raise ValueError(f"tau shape {tuple(tau.shape)} does not prefix x shape {tuple(x.shape)}")
    return tau.reshape(tuple(tau.shape) + (1,) * (x.dim() - tau.dim()))


@dataclass(frozen=True)
class RectifiedFlow:
    """Stateless rectified-flow scheduler.

    ``tau_dist`` selects the training noise-level distribution:
    ``"logit_normal"`` (default; tau = sigmoid(m + s * n), n ~ N(0, 1), as in SD3 /
    Cosmos-Predict2.5, concentrating updates at intermediate noise levels) or ``"uniform"``
    (tau ~ U[0, 1]).  ``tau_min``/``tau_max`` clip the sampled levels.
    """
    tau_dist: str = "logit_normal"
    logit_mean: float = 0.0
    logit_std: float = 1.0
    tau_min: float = 0.0
    tau_max: float = 1.0

    def __post_init__(self):
        if self.tau_dist not in TAU_DISTS:
            raise ValueError(f"RectifiedFlow.tau_dist must be one of {TAU_DISTS}, got {self.tau_dist!r}")
        if not 0.0 <= self.tau_min < self.tau_max <= 1.0:
            raise ValueError(f"RectifiedFlow needs 0 <= tau_min < tau_max <= 1, got {self.tau_min}, {self.tau_max}")
        if self.logit_std <= 0:
            raise ValueError(f"RectifiedFlow.logit_std must be > 0, got {self.logit_std}")

    # --- training -------------------------------------------------------------------
    def sample_tau(self, batch: int, generator: torch.Generator | None = None,
                   device: torch.device | str | None = None) -> torch.Tensor:  # (B,)
        if self.tau_dist == "uniform":
            tau = torch.rand(batch, generator=generator, device=device)
        else:
            n = torch.randn(batch, generator=generator, device=device)
            tau = torch.sigmoid(self.logit_mean + self.logit_std * n)
        return tau.clamp(self.tau_min, self.tau_max)

    @staticmethod
    def add_noise(x0: torch.Tensor, noise: torch.Tensor, tau: torch.Tensor | float) -> torch.Tensor:
        """x_tau = (1 - tau) x0 + tau noise; tau () / (B,) / (B, F) broadcast over x0 (B, F, ...)."""
        t = _expand(tau, x0)
        return (1.0 - t) * x0 + t * noise

    @staticmethod
    def target(x0: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """v* = noise - x0, same shape as x0."""
        return noise - x0

    @staticmethod
    def x0_estimate(x_tau: torch.Tensor, tau: torch.Tensor | float, v: torch.Tensor) -> torch.Tensor:
        """x0^ = x_tau - tau v."""
        return x_tau - _expand(tau, x_tau) * v

    # --- sampling -------------------------------------------------------------------
    @staticmethod
    def step(x: torch.Tensor, v: torch.Tensor, tau: torch.Tensor | float,
             tau_next: torch.Tensor | float) -> torch.Tensor:
        """One Euler step x(tau_next) = x(tau) + (tau_next - tau) v."""
        return x + (_expand(tau_next, x) - _expand(tau, x)) * v

    @staticmethod
    def timesteps(n_steps: int, device: torch.device | str | None = None) -> torch.Tensor:  # (n_steps + 1,)
        """Uniform grid from 1 down to 0 (both included)."""
        if n_steps < 1:
            raise ValueError(f"n_steps must be >= 1, got {n_steps}")
        return torch.linspace(1.0, 0.0, n_steps + 1, device=device)

    def sample(self, velocity_fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
               noise: torch.Tensor, n_steps: int,
               on_hidden: Callable[[int, Any], None] | None = None) -> torch.Tensor:
        """Integrate from tau = 1 (``noise``, (B, ...)) to tau = 0.

        ``velocity_fn(x, tau)`` gets the current state (B, ...) and tau as a (B,) tensor and
        returns v of the state's shape.  With ``on_hidden`` it returns ``(v, hidden)`` instead and
        ``on_hidden(i, hidden)`` receives step ``i``'s hidden state (the WAM's heads and readout
        read the denoiser's hidden states of the first and last steps).
        """
        taus = self.timesteps(n_steps, device=noise.device).to(noise.dtype)
        x = noise
        for i in range(n_steps):
            tau = taus[i].expand(noise.shape[0])          # (B,)
            tau_next = taus[i + 1].expand(noise.shape[0])  # (B,)
            v = velocity_fn(x, tau)
            if on_hidden is not None:
                v, hidden = v
                on_hidden(i, hidden)
            x = self.step(x, v, tau, tau_next)
        return x
