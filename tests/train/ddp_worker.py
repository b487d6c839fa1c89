"""Run by ``torchrun --nproc_per_node 2`` in test_ddp.py: the Trainer on the toy model under DDP.

Each rank initialises the model with its own seed (DDP must broadcast rank 0's weights), draws
its own batches, records how often it called save_checkpoint, and dumps its final raw and EMA
weights to ``<report_dir>/rank<r>.pt`` for the test to compare.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import torch

from hapticwam.train import ddp, trainer as trainer_mod
from hapticwam.train.trainer import Trainer
from tests.train.toy import TinyRegressor, make_batch


def main(out_dir: str, report_dir: str) -> None:
    torch.set_num_threads(1)
    info = ddp.setup_distributed()
    calls = []
    real_save = trainer_mod.save_checkpoint

    def counting_save(out_dir, model, kind, config, normalizers, extra=None, **kw):
        calls.append(extra["step"])
        real_save(out_dir, model, kind, config, normalizers, extra, **kw)
    trainer_mod.save_checkpoint = counting_save
    torch.manual_seed(100 + info.rank)
    model = TinyRegressor()
    tr = Trainer(model, model.groups(), steps=6, warmup=1, ema_decay=0.9, out_dir=out_dir, kind="toy",
                 config={}, normalizers={}, bf16=False, log_every=2, ckpt_every=3, progress=False)
    res = tr.fit(lambda step: make_batch(step, rank=info.rank, batch=8),
                 eval_fn=lambda m: {"w": float(m.head.weight.sum())}, eval_every=3)
    torch.save({"model": tr.model.state_dict(), "ema": tr.ema_model.state_dict(), "result": res,
                "world_size": info.world_size, "backend": info.backend, "is_wrapped": tr.wrapped is not tr.model},
               Path(report_dir) / f"rank{info.rank}.pt")
    (Path(report_dir) / f"saves{info.rank}.json").write_text(json.dumps(calls))
    ddp.cleanup()


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
