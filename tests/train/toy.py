"""A tiny regression model and its deterministic batches, shared by the trainer and DDP tests."""
from __future__ import annotations

import torch
from torch import nn

from hapticwam.train.ddp import step_generator


class TinyRegressor(nn.Module):
    """y = MLP(x) with a frozen input scale, a float buffer, dropout (uses the global RNG) and
    a noisy target (global RNG too), so resume tests exercise every piece of saved state."""

    def __init__(self, d_in=4, d_hidden=8):
        super().__init__()
        self.frozen = nn.Linear(d_in, d_in)
        self.frozen.requires_grad_(False)
        self.body = nn.Sequential(nn.Linear(d_in, d_hidden), nn.Tanh(), nn.Dropout(0.1))
        self.head = nn.Linear(d_hidden, 1)
        self.register_buffer("calls", torch.zeros(()))          # a float buffer the EMA averages

    def forward(self, batch):
        self.calls += 1
        x, y = batch["x"], batch["y"]
        pred = self.head(self.body(self.frozen(x)))
        noise = 0.01 * torch.randn_like(y)
        loss = ((pred - y - noise) ** 2).mean()
        return loss, {"mse": loss.detach(), "pred_mean": float(pred.detach().mean())}

    def groups(self, lr_body=1e-2, lr_head=3e-2):
        return [{"params": list(self.body.parameters()), "lr": lr_body, "name": "body"},
                {"params": list(self.head.parameters()), "lr": lr_head, "name": "head"}]


def make_batch(step: int, seed: int = 0, rank: int = 0, batch: int = 16) -> dict:
    g = step_generator(seed, step, rank)
    x = torch.randn(batch, 4, generator=g)
    return {"x": x, "y": x.sum(1, keepdim=True).sin(), "names": ["a"] * batch}
