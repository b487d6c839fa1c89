"""The run skeleton that the teacher, distillation (HID) and Diffusion Policy runs fill in.

    report = run_training(trainer, StepBatches(train, batch_size), evaluate, eval_every,
                          build_report, resume=resume)

Each run builds its model, data, evaluation and :class:`~hapticwam.train.trainer.Trainer`;
:func:`run_training` then does the same four things for all of them:

1. the initial evaluation, ``out_dir/eval_initial.json`` (``initial()``; by default
   ``evaluate(trainer.model)``), read back instead when resuming a run that wrote it;
2. ``trainer.fit`` (checkpoint cadence, ``metrics.jsonl`` lines and resume are the Trainer's);
3. the final evaluation: the Trainer's of the EMA model at the last step (same fixed batches and
   noise), else ``evaluate(trainer.ema_model)``;
4. ``out_dir/report.json`` = ``report(outcome)`` (rank 0), then a check that the run left a
   checkpoint of the Trainer's kind.
"""
from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any, Callable, NamedTuple

from hapticwam.checkpoint import CONFIG, read_checkpoint_config
from hapticwam.fileio import write_json
from hapticwam.train import ddp
from hapticwam.train.trainer import Trainer

REPORT = "report.json"
INITIAL_EVAL = "eval_initial.json"


class Outcome(NamedTuple):
    """What a run's ``report`` hook builds the report from."""
    initial: Any            # the eval_initial.json document (``initial()``'s or ``evaluate``'s)
    final: dict             # the EMA model's evaluation at the last step
    result: dict            # Trainer.fit's {"step", "metrics", "eval"}
    fit_s: float            # seconds in Trainer.fit


def is_resuming(out_dir, resume: bool) -> bool:
    """``resume`` and ``out_dir`` holds a checkpoint to resume (its config)."""
    return bool(resume) and (Path(out_dir) / CONFIG).is_file()


def _write(path, obj) -> None:
    write_json(path, obj, indent=1, default=float)


def run_training(trainer: Trainer, batches: Callable[[int], dict], evaluate: Callable[[Any], dict],
                 eval_every: int, report: Callable[[Outcome], dict], resume: bool = False,
                 initial: Callable[[], Any] | None = None) -> dict:
    """Initial evaluation, ``trainer.fit``, final evaluation and ``report.json`` (module docstring);
    returns the report."""
    out_dir = trainer.out_dir
    init_path = out_dir / INITIAL_EVAL
    if is_resuming(out_dir, resume) and init_path.is_file():
        initial_doc = json.loads(init_path.read_text())
    else:
        initial_doc = initial() if initial is not None else evaluate(trainer.model)
        if ddp.is_main():
            out_dir.mkdir(parents=True, exist_ok=True)
            _write(init_path, initial_doc)

    t0 = time.perf_counter()
    result = trainer.fit(batches, eval_fn=evaluate, eval_every=eval_every, resume=resume)
    fit_s = time.perf_counter() - t0
    final = dict(result["eval"]) if result.get("eval") else evaluate(trainer.ema_model)
    doc = report(Outcome(initial_doc, final, result, fit_s))
    if ddp.is_main():
        _write(out_dir / REPORT, doc)
    read_checkpoint_config(out_dir, expected_kind=trainer.kind)         # the run left a checkpoint
    return doc
