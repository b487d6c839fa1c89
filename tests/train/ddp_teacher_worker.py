"""The real (tiny) teacher under DDP, for test_ddp.py.

``torchrun --nproc_per_node 2 ddp_teacher_worker.py DATA BACKBONE REPORT`` trains the HapticWAM
teacher (``ci`` profile model on a tiny random backbone) for :data:`STEPS` updates through the
project's :class:`Trainer` (DDP over gloo), each rank on its :data:`PER_RANK` windows of the
global batch (:class:`StepBatches`), and dumps its trainable weights to ``REPORT/rank<r>.pt``.

:func:`train_reference` is the single-process run on the same global batches: the same Trainer
with the global batch of ``2 * PER_RANK`` windows.  The teacher's objective draws its noise
(flow noise, noise levels, the ACC's inner pass) from the global torch generator per forward
pass, so the reference cannot draw one rank's noise for one half of its batch in one call; it
runs each step's global batch as the two ranks' halves, each with the generator state that rank
has (:func:`ddp.rank_seed` seeds it, as the Trainer does), and averages the two losses: the
gradient DDP's all-reduce must produce.  Everything else (optimizer, clipping, schedule, EMA) is
the one Trainer code path.
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch
from torch import nn

from hapticwam.configs import get_profile
from hapticwam.train import ddp
from hapticwam.train.evaluation import window_samplers
from hapticwam.train.teacher import StepBatches, fit_normalizers
from hapticwam.train.trainer import Trainer

STEPS = 3
PER_RANK = 2
WORLD = 2
SEED = 0


def build_teacher(data_dir, backbone_dir):
    """The teacher as ``train_teacher`` builds it (``ci`` profile), and its training sampler."""
    from hapticwam.models.wam import HapticWAM, load_backbone
    exp = get_profile("ci")
    train_s, _, _ = window_samplers(exp, data_dir, (), seed=exp.train.seed)
    codec, norm = fit_normalizers(train_s, action_repr=exp.model.action_repr)
    vae, dit, text = load_backbone(backbone_dir)
    torch.manual_seed(123)                       # the new modules' initialisation (broadcast by DDP)
    model = HapticWAM(exp.model, student=False, codec_scales=codec, hht_norm=norm, vae=vae, dit=dit, text=text)
    return model, train_s, exp.train


def make_trainer(model: nn.Module, groups, out_dir, tc) -> Trainer:
    return Trainer(model, groups, steps=STEPS, warmup=1, ema_decay=0.9, out_dir=out_dir, kind="teacher",
                   config={}, normalizers={}, grad_clip=tc.grad_clip, weight_decay=tc.weight_decay, bf16=False,
                   log_every=1, ckpt_every=100, seed=SEED, progress=False)


def trainable_state(model: nn.Module) -> dict[str, torch.Tensor]:
    return {k: p.detach().clone() for k, p in ddp.unwrap(model).named_parameters() if p.requires_grad}


class RanksInOneProcess(nn.Module):
    """``forward(global batch)``: the mean of the teacher's losses on the ``WORLD`` rank slices,
    each slice under the torch generator state its rank would have."""

    def __init__(self, teacher: nn.Module):
        super().__init__()
        self.teacher = teacher
        self.states = []
        for r in range(WORLD):
            torch.manual_seed(ddp.rank_seed(SEED, r))
            self.states.append(torch.get_rng_state())

    def forward(self, batch):
        losses, metrics = [], []
        for r in range(WORLD):
            sl = slice(r * PER_RANK, (r + 1) * PER_RANK)
            part = {k: v[sl] if isinstance(v, (torch.Tensor, np.ndarray, list)) else v for k, v in batch.items()}
            torch.set_rng_state(self.states[r])
            loss, m = self.teacher(part)
            self.states[r] = torch.get_rng_state()
            losses.append(loss)
            metrics.append(m)
        return sum(losses) / WORLD, {k: sum(m[k] for m in metrics) / WORLD for k in metrics[0]}


def train_reference(data_dir, backbone_dir, out_dir) -> tuple[dict, dict]:
    """Single process, global batch ``WORLD * PER_RANK``; returns (initial, final) trainable weights."""
    model, train_s, tc = build_teacher(data_dir, backbone_dir)
    initial = trainable_state(model)
    tr = make_trainer(RanksInOneProcess(model), model.param_groups(tc), out_dir, tc)
    tr.fit(StepBatches(train_s, WORLD * PER_RANK))
    return initial, trainable_state(model)


def main(data_dir: str, backbone_dir: str, report_dir: str) -> None:
    torch.set_num_threads(1)
    info = ddp.setup_distributed()
    model, train_s, tc = build_teacher(data_dir, backbone_dir)
    if info.rank == 1:                           # a different start: DDP must broadcast rank 0's weights
        with torch.no_grad():
            for p in model.parameters():
                if p.requires_grad:
                    p.add_(0.01)
    tr = make_trainer(model, model.param_groups(tc), Path(report_dir) / "run", tc)
    assert tr.wrapped is not tr.model, "the Trainer did not wrap the teacher in DDP"
    tr.fit(StepBatches(train_s, PER_RANK))
    torch.save({"weights": trainable_state(tr.model), "world_size": info.world_size, "backend": info.backend,
                "step": tr.step}, Path(report_dir) / f"rank{info.rank}.pt")
    ddp.cleanup()


if __name__ == "__main__":
    main(*sys.argv[1:4])
