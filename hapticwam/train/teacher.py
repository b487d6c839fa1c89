"""Teacher training (paper, Training and Inference) and the simulation / rollout fine-tuning stage.

    result = train_teacher("data/quick", "ckpt/backbone", "ckpt/teacher", profile="quick")

1. windows: a :class:`WindowSampler` over the dataset's train split (plus every episode of the
   ``rollouts`` dataset directories, DAgger-style) and one over the val split;
2. normalisers: :class:`CodecScales` and :class:`HHTNorm` fitted on up to
   ``NORM_WINDOWS`` training windows (reused from the checkpoint when fine-tuning / resuming);
3. the teacher: frozen backbone from ``backbone_dir`` + LoRA + new modules
   (``finetune_from=DIR``: the weights of a teacher checkpoint instead);
4. the shared :class:`~hapticwam.train.trainer.Trainer` (AdamW, warm-up + cosine, EMA, atomic
   checkpoints of kind ``"teacher"`` in ``out_dir``, ``metrics.jsonl``, resume, DDP);
   fine-tuning uses ``TrainConfig.finetune_steps``, LRs x ``finetune_lr_scale`` and EMA
   ``finetune_ema_decay``; masked losses follow from ``has_tactile`` / ``action_weight``; the
   run (initial evaluation, fit, report) is :func:`~hapticwam.train.runner.run_training`'s;
5. ``out_dir/report.json``: initial and final validation metrics (:func:`evaluate_teacher`)
   and whether the deployed (EMA) teacher beats the majority-event and repeat-last-action
   baselines.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import torch

from hapticwam.configs import ExperimentConfig, get_profile
from hapticwam.data.windows import WindowSampler, collate
from hapticwam.models.contact_codec import CodecScales
from hapticwam.models.hht import HHTNorm
from hapticwam.models.wam import HapticWAM, load_backbone, wam_from_checkpoint
from hapticwam.train import ddp
from hapticwam.checkpoint import load_checkpoint
from hapticwam.train.evaluation import (baseline_comparisons, evaluate_teacher, evaluation_batches,
                                        evaluation_indices, window_samplers)
from hapticwam.train.runner import Outcome, is_resuming, run_training
from hapticwam.train.trainer import Trainer

KIND = "teacher"
NORM_WINDOWS = 64
# the report's "event" entry: the EMA model's event-readout numbers (teacher and student)
EVENT_REPORT_KEYS = ("event_accuracy", "event_macro_f1", "event_majority_accuracy", "event_majority_macro_f1",
                     "event_majority_class", "event_labels")


class StepBatches:
    """``next_batch(step)`` for the Trainer: deterministic, resumable, distinct per rank.

    Global window position ``k = (step * world + rank) * batch_size + i`` walks the sampler's
    ``epoch_order(k // len)`` (episode-blocked, so the LRU cache decodes each episode about
    once per epoch).  Numeric arrays become tensors.
    """

    def __init__(self, sampler: WindowSampler, batch_size: int):
        if len(sampler) == 0:
            raise ValueError("StepBatches: the sampler has no windows")
        self.sampler, self.batch_size = sampler, int(batch_size)
        self._orders: dict[int, np.ndarray] = {}

    def _order(self, epoch: int) -> np.ndarray:
        if epoch not in self._orders:
            self._orders = {epoch: self.sampler.epoch_order(epoch)}       # keep one epoch's order
        return self._orders[epoch]

    def indices(self, step: int, rank: int = 0, world: int = 1) -> list[int]:
        n = len(self.sampler)
        start = (int(step) * world + rank) * self.batch_size
        return [int(self._order(k // n)[k % n]) for k in range(start, start + self.batch_size)]

    def __call__(self, step: int) -> dict:
        idx = self.indices(step, ddp.get_rank(), ddp.get_world_size())
        batch = collate([self.sampler[i] for i in idx])
        return {k: torch.from_numpy(v) if isinstance(v, np.ndarray) and v.dtype.kind in "biuf" else v
                for k, v in batch.items()}


def fit_normalizers(sampler: WindowSampler, n: int = NORM_WINDOWS,
                    action_repr: str = "residual") -> tuple[CodecScales, HHTNorm]:
    """Codec scales and HHT input statistics from up to ``n`` evenly spread training windows
    (action scales of the chunk as the model packs it, ``action_repr``)."""
    batch = collate([sampler[int(i)] for i in evaluation_indices(len(sampler), n)])
    batch = {k: v for k, v in batch.items() if isinstance(v, np.ndarray) and v.dtype.kind in "biuf"}
    return CodecScales.fit(batch, action_repr=action_repr), HHTNorm.fit(batch)


def _normalizers_from(ckpt_dir) -> tuple[CodecScales, HHTNorm]:
    _, _, norms, _ = load_checkpoint(ckpt_dir, expected_kind=KIND)
    return CodecScales.from_dict(norms["codec"]), HHTNorm.from_dict(norms["hht"])


# ModelConfig settings a fine-tune takes from its ``config`` rather than from the checkpoint
FINETUNE_MODEL_FIELDS = ("grip_loss_weight", "locator_frame", "history_noise")


def train_teacher(data_dir, backbone_dir, out_dir, profile: str = "quick", resume: bool = False,
                  finetune_from=None, rollouts=(), config: ExperimentConfig | None = None,
                  progress: bool = True, locator_dir=None) -> dict:
    """Train (or fine-tune) the tactile teacher; returns the report written to ``out_dir/report.json``.

    ``config`` overrides the named ``profile``.  With ``finetune_from`` the backbone comes
    from that teacher checkpoint and ``backbone_dir`` may be None.  ``locator_dir``: a trained
    object locator (:mod:`hapticwam.train.locator`), needed when the profile's model has
    ``object_locator`` (a resumed or fine-tuned run restores it from its checkpoint).
    """
    exp = config or get_profile(profile)
    tc = exp.train
    out_dir = Path(out_dir)
    torch.manual_seed(tc.seed)
    train_s, val_s, data_info = window_samplers(exp, data_dir, tuple(rollouts), seed=exp.train.seed)

    finetune = finetune_from is not None
    resuming = is_resuming(out_dir, resume)
    if finetune:
        state, cfg, norms, _ = load_checkpoint(finetune_from, expected_kind=KIND)
        model = wam_from_checkpoint(state, cfg, norms)
        # an action readout was fitted on the old weights' features: the fine-tune leaves it behind
        # (refit it on the new teacher with hapticwam train-readout)
        model.attach_readout(None)
        # the checkpoint's model, trained on; a fine-tune may change only the settings that add no
        # weights (FINETUNE_MODEL_FIELDS: the gripper loss weight, the image the locator reads, the
        # training noise on the previous chunk)
        model.cfg = dataclasses.replace(model.cfg, **{k: getattr(exp.model, k) for k in FINETUNE_MODEL_FIELDS})
    else:
        if backbone_dir is None:
            raise ValueError("train_teacher needs backbone_dir (or finetune_from)")
        codec, norm = _normalizers_from(out_dir) if resuming else fit_normalizers(train_s, action_repr=exp.model.action_repr)
        vae, dit, text = load_backbone(backbone_dir)
        model = HapticWAM(exp.model, student=False, codec_scales=codec, hht_norm=norm, vae=vae, dit=dit, text=text)
        if exp.model.object_locator and not resuming:
            if locator_dir is None:
                raise ValueError(f"train_teacher: profile {exp.name!r} has ModelConfig.object_locator; "
                                 f"give locator_dir (--locator DIR, from hapticwam train-locator)")
            from hapticwam.train.locator import load_locator
            model.set_locator(load_locator(locator_dir))
    if finetune:
        steps, ema = tc.finetune_steps, tc.finetune_ema_decay
        lr_cfg = dataclasses.replace(tc, lr_lora=tc.lr_lora * tc.finetune_lr_scale, lr_new=tc.lr_new * tc.finetune_lr_scale)
    else:
        steps, ema, lr_cfg = tc.steps, tc.ema_decay, tc
    warmup = min(tc.warmup, steps)
    run_config = {**model.checkpoint_config(), "profile": exp.name, "experiment": exp.to_dict(),
                  "stage": "finetune" if finetune else "train", "data": data_info,
                  "backbone_dir": None if backbone_dir is None else str(backbone_dir),
                  "finetune_from": None if finetune_from is None else str(finetune_from),
                  "locator_dir": None if locator_dir is None else str(locator_dir)}
    trainer = Trainer(model, model.param_groups(lr_cfg), steps=steps, warmup=warmup, ema_decay=ema,
                      out_dir=out_dir, kind=KIND, config=run_config, normalizers=model.normalizers(),
                      grad_clip=tc.grad_clip, weight_decay=tc.weight_decay, bf16=tc.bf16,
                      log_every=tc.log_every, ckpt_every=tc.ckpt_every, seed=tc.seed,
                      desc="finetune-teacher" if finetune else "teacher", progress=progress)

    val_batches = evaluation_batches(val_s, tc.eval_batches, tc.batch_size)
    evaluate = lambda m: evaluate_teacher(m, val_batches, tc.eval_batches, n_steps=tc.offline_flow_steps,   # noqa: E731
                                          seed=tc.seed)

    def report(o: Outcome) -> dict:
        trainable, total = model.report_params()
        terms = sorted(k for k in o.initial if k == "loss" or k.startswith("l_"))
        doc = {
            "kind": KIND, "profile": exp.name, "stage": run_config["stage"], "steps": o.result["step"],
            "batch_size": tc.batch_size, "data": data_info,
            "params": {"trainable": trainable, "total": total},
            "val_loss": {k: {"initial": o.initial[k], "final": o.final[k]} for k in terms},
            "event": {k: o.final.get(k) for k in EVENT_REPORT_KEYS},
            "action": {k: o.final[k] for k in o.final if k.startswith("action_")},
            "initial": o.initial, "final": o.final, "baselines": baseline_comparisons(o.final),
            "timing": {"fit_s": o.fit_s, "train_steps_per_s": o.result["metrics"].get("steps_per_s")},
            "checkpoint": str(out_dir),
        }
        doc["learning_works"] = doc["baselines"]["learning_works"]
        return doc

    return run_training(trainer, StepBatches(train_s, tc.batch_size), evaluate, tc.eval_every, report,
                        resume=resume)
