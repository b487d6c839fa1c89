"""Backbone pretraining: the causal video VAE, then the DiT as a video world model; both then frozen.

No Cosmos weights can be loaded offline, so the workbench pretrains its own small backbone on
the collected (simulated) video (DESIGN, Model), in two resumable stages of the shared
:class:`~hapticwam.train.trainer.Trainer`::

    out_dir/vae/        kind "vae":      the VAE (state keys "vae.*"), latent stats fitted
    out_dir/backbone/   kind "backbone": everything downstream needs in one checkpoint — the
                        frozen VAE ("vae.*"), the DiT ("dit.*") and the text encoder ("text.*")
    out_dir/report.json {"vae": {...}, "backbone": {...}, "params": {...}, ...}

The file format and its readers live in :mod:`hapticwam.models.backbone`, so models never
import training code.
"""
from __future__ import annotations

import dataclasses
import time
import warnings
from pathlib import Path

import torch
from torch import nn

from hapticwam.checkpoint import CheckpointError, read_checkpoint_config, save_checkpoint
from hapticwam.configs import ExperimentConfig, get_profile
from hapticwam.data.clips import CLIP_FRAMES, CLIP_HZ, CLIP_SIZE, ClipSource, to_unit_range
from hapticwam.data.manifest import episode_paths, manifest_fingerprint
from hapticwam.fileio import write_json
from hapticwam.models.backbone import (BACKBONE_KIND, VAE_KIND, BackboneObjective, VAEObjective, load_backbone,
                                       load_vae)
from hapticwam.models.dit import DiT, DiTConfig, dit_config
from hapticwam.models.flow import RectifiedFlow
from hapticwam.models.text import TextEncoder
from hapticwam.models.vae import CausalVideoVAE, VAEConfig, psnr
from hapticwam.train import ddp
from hapticwam.train.trainer import Trainer

REPORT = "report.json"
EVAL_CHUNK = 8            # clips per no-grad forward in evaluation


# --- configs ------------------------------------------------------------------------------------
def _profile(profile) -> ExperimentConfig:
    return profile if isinstance(profile, ExperimentConfig) else get_profile(profile)


def vae_config(cfg: ExperimentConfig) -> VAEConfig:
    return VAEConfig(base_channels=cfg.model.vae_base_channels)


def backbone_dit_config(cfg: ExperimentConfig) -> DiTConfig:
    return dit_config(cfg.model.dit_size, text_dim=cfg.model.text_dim)


def text_encoder_config(cfg: ExperimentConfig) -> dict:
    return {"dim": cfg.model.text_dim, "max_tokens": 16, "vocab_size": 4096, "seed": 0}


def _stage_warmup(cfg: ExperimentConfig, steps: int) -> int:
    # the profiles set no per-stage warm-up: ``TrainConfig.warmup``, at most a tenth of the stage
    return min(cfg.train.warmup, max(1, steps // 10), steps)


def _count(m: nn.Module) -> int:
    return sum(p.numel() for p in m.parameters())


# --- evaluation -----------------------------------------------------------------------------------
@torch.no_grad()
def vae_val_metrics(vae: CausalVideoVAE, clips: torch.Tensor | None, gel: torch.Tensor | None) -> dict:
    """Posterior-mean reconstruction of uint8 clips (N, 13, H, W, 3) and gel images (G, H, W, 3):
    ``{"psnr_rgb", "rec_rgb", "psnr_gel", "rec_gel", "loss"}`` (loss = rec_rgb + rec_gel)."""
    out: dict[str, float] = {}
    was = vae.training
    vae.eval()
    for name, x in (("rgb", clips), ("gel", None if gel is None else gel[:, None])):
        if x is None:
            continue
        rec, ref = [], []
        for b in range(0, len(x), EVAL_CHUNK):
            v = to_unit_range(x[b:b + EVAL_CHUNK])                                # (b, T, 3, H, W)
            rec.append(vae.decode_raw(vae.encode_raw(v)[0]).clamp(-1, 1))
            ref.append(v)
        rec, ref = torch.cat(rec), torch.cat(ref)
        out[f"rec_{name}"] = float(torch.mean((rec - ref) ** 2))
        out[f"psnr_{name}"] = float(psnr(rec, ref))
    vae.train(was)
    out["loss"] = out.get("rec_rgb", 0.0) + out.get("rec_gel", 0.0)
    return out


@torch.no_grad()
def backbone_val_loss(objective: BackboneObjective, latents: torch.Tensor, texts: list[str], seed: int = 0) -> float:
    """Mean rectified-flow loss over fixed latents (N, 4, C, h, w) with fixed noise (``seed``)."""
    g = torch.Generator().manual_seed(seed)
    losses = []
    for b in range(0, len(latents), EVAL_CHUNK):
        z = latents[b:b + EVAL_CHUNK]
        loss, _ = objective({"latents": z, "text": texts[b:b + EVAL_CHUNK], "generator": g})
        losses.append(float(loss) * len(z))
    return sum(losses) / len(latents)


# --- data -----------------------------------------------------------------------------------------
def _sources(data_dir) -> tuple[ClipSource, ClipSource | None]:
    train = ClipSource(episode_paths(data_dir, split="train"))
    val_paths = episode_paths(data_dir, split="val")
    val = ClipSource(val_paths) if val_paths else None
    if val is None or not val.has_clips:
        warnings.warn(f"{data_dir}: the validation split has no usable RGB episodes; validation metrics are "
                      f"measured on the train split", stacklevel=3)
        val = None
    return train, val


def _tensor_clips(src: ClipSource, n: int):
    clips, texts = src.fixed_clips(n)
    return torch.from_numpy(clips), texts


# --- stages ---------------------------------------------------------------------------------------
def _stage_done(ckpt_dir: Path, kind: str) -> bool:
    try:
        return bool(read_checkpoint_config(ckpt_dir, kind)["extra"].get("stage_complete"))
    except CheckpointError:
        return False


def _common_config(cfg: ExperimentConfig, data_dir) -> dict:
    return {"profile": cfg.name, "data_dir": str(data_dir), "data_manifest": manifest_fingerprint(data_dir),
            "pretrain": dataclasses.asdict(cfg.pretrain),
            "vae": dataclasses.asdict(vae_config(cfg)),
            "clip": {"n_frames": CLIP_FRAMES, "frame_hz": CLIP_HZ, "size": list(CLIP_SIZE)},
            "experiment": cfg.to_dict()}         # the resolved config the run used (profile + --set)


def _trainer(objective, groups, steps, cfg: ExperimentConfig, out, kind, config, desc) -> Trainer:
    """A stage's Trainer: EMA decay (with EMA warm-up), clipping, intervals and bf16 from ``TrainConfig``."""
    t = cfg.train
    return Trainer(objective, groups, steps=steps, warmup=_stage_warmup(cfg, steps), ema_decay=t.ema_decay,
                   out_dir=out, kind=kind, config=config, normalizers={}, grad_clip=t.grad_clip,
                   weight_decay=t.weight_decay, bf16=t.bf16, log_every=t.log_every,
                   ckpt_every=t.ckpt_every, seed=cfg.pretrain.seed, desc=desc)


def _train_vae(cfg, data_dir, out: Path, train: ClipSource, val_clips, val_gel, resume: bool) -> tuple:
    """Stage (a): :class:`CausalVideoVAE` on RGB clips (13 frames at 4 Hz, 64 x 64) and gel images
    (resized to 64 x 64, single frames) of the train split, loss = clip loss + gel loss
    (:meth:`CausalVideoVAE.loss` each: MSE + KL).  The EMA weights are deployed, then
    :meth:`CausalVideoVAE.fit_latent_stats` normalises the latent space on train clips (RGB: what
    the DiT models; gel latents pass through the teacher's learned fusion conv, which absorbs their
    scale).  Reconstruction PSNR (posterior mean) is measured on validation clips and gel images.
    """
    p = cfg.pretrain
    config = _common_config(cfg, data_dir)
    if resume and _stage_done(out, VAE_KIND):
        vae = load_vae(out)[0]
        return vae, read_checkpoint_config(out, VAE_KIND)["extra"]["report"]
    torch.manual_seed(p.seed)
    vae = CausalVideoVAE(vae_config(cfg))
    initial = vae_val_metrics(vae, val_clips, val_gel)
    objective = VAEObjective(vae)
    tr = _trainer(objective, [{"params": list(vae.parameters()), "lr": p.vae_lr, "name": "vae"}], p.vae_steps,
                  cfg, out, VAE_KIND, config, "pretrain vae")

    def next_batch(step):
        rng = ddp.step_rng(p.seed, step)
        clips, _ = train.sample_clips(rng, p.vae_batch)
        batch = {"rgb": torch.from_numpy(clips)}
        if train.has_gel:
            batch["gel"] = torch.from_numpy(train.sample_gel(rng, p.vae_batch))
        return batch

    res = tr.fit(next_batch, eval_fn=lambda m: vae_val_metrics(m.vae, val_clips[:4], None if val_gel is None
                                                                else val_gel[:8]),
                 eval_every=cfg.train.eval_every, resume=resume)
    vae = tr.ema_model.vae
    fit_clips = torch.from_numpy(train.fixed_clips(max(8, 4 * p.vae_batch))[0])
    vae.fit_latent_stats(to_unit_range(fit_clips))
    final = vae_val_metrics(vae, val_clips, val_gel)
    report = {"psnr_rgb_val": final.get("psnr_rgb"), "psnr_gel_val": final.get("psnr_gel"),
              "steps": res["step"], "initial_loss": initial["loss"], "final_loss": final["loss"],
              "initial_psnr_rgb_val": initial.get("psnr_rgb"), "train_loss_last": res["metrics"].get("loss"),
              "latent_shift": vae.shift.tolist(), "latent_scale": vae.scale.tolist()}
    if ddp.is_main():
        save_checkpoint(out, VAEObjective(vae), VAE_KIND, config, {},
                        extra={"stage_complete": True, "step": res["step"], "report": report})
    ddp.barrier()
    vae.requires_grad_(False).eval()
    return vae, report


def _train_backbone(cfg, data_dir, out: Path, vae: CausalVideoVAE, train: ClipSource, val_clips, val_texts,
                    resume: bool) -> tuple:
    """Stage (b): the DiT learns future-frame prediction by rectified flow, Eqs. (4)-(6)
    (:func:`video_pretrain_loss`), on posterior-mean latents of the frozen VAE, conditioned on the
    task text through the frozen :class:`TextEncoder`.  The validation loss uses fixed noise, so
    the initial and final values compare.
    """
    p = cfg.pretrain
    config = {**_common_config(cfg, data_dir), "dit": dataclasses.asdict(backbone_dit_config(cfg)),
              "text": text_encoder_config(cfg), "flow": dataclasses.asdict(RectifiedFlow())}
    if resume and _stage_done(out, BACKBONE_KIND):
        return read_checkpoint_config(out, BACKBONE_KIND)["extra"]["report"]
    torch.manual_seed(p.seed + 1)
    objective = BackboneObjective(vae, DiT(backbone_dit_config(cfg)), TextEncoder(**text_encoder_config(cfg)))
    val_latents = torch.cat([objective.latents(val_clips[b:b + EVAL_CHUNK])
                             for b in range(0, len(val_clips), EVAL_CHUNK)])
    initial = backbone_val_loss(objective, val_latents, val_texts, p.seed)
    tr = _trainer(objective, [{"params": list(objective.dit.parameters()), "lr": p.backbone_lr, "name": "dit"}],
                  p.backbone_steps, cfg, out, BACKBONE_KIND, config, "pretrain backbone")

    def next_batch(step):
        clips, texts = train.sample_clips(ddp.step_rng(p.seed + 1, step), p.backbone_batch)
        return {"rgb": torch.from_numpy(clips), "text": texts}

    res = tr.fit(next_batch, eval_fn=lambda m: {"val_loss": backbone_val_loss(m, val_latents, val_texts, p.seed)},
                 eval_every=cfg.train.eval_every, resume=resume)
    final = backbone_val_loss(tr.ema_model, val_latents, val_texts, p.seed)
    report = {"initial_val_loss": initial, "final_val_loss": final, "steps": res["step"],
              "train_loss_last": res["metrics"].get("loss")}
    if ddp.is_main():
        save_checkpoint(out, tr.ema_model, BACKBONE_KIND, config, {},
                        extra={"stage_complete": True, "step": res["step"], "report": report})
    ddp.barrier()
    return report


def pretrain(data_dir, out_dir, profile: str | ExperimentConfig = "quick", resume: bool = False,
             config: ExperimentConfig | None = None) -> dict:
    """Pretrain and freeze the VAE and the video DiT on ``data_dir``; write checkpoints + report.json.

    ``profile`` is a profile name or an :class:`ExperimentConfig`; ``resume`` continues each stage
    from its last checkpoint (a finished stage is loaded, not retrained).  Returns the report.
    """
    cfg = _profile(config if config is not None else profile)      # config: the resolved experiment
    out = Path(out_dir)
    t0 = time.time()
    train, val = _sources(data_dir)
    ev = val or train
    n_val = max(4, 2 * cfg.pretrain.vae_batch)
    val_clips, val_texts = _tensor_clips(ev, n_val)
    val_gel = torch.from_numpy(ev.fixed_gel(n_val)) if ev.has_gel else None
    vae, vae_report = _train_vae(cfg, data_dir, out / VAE_KIND, train, val_clips, val_gel, resume)
    bb_report = _train_backbone(cfg, data_dir, out / BACKBONE_KIND, vae, train, val_clips, val_texts, resume)
    vae_, dit, text, _ = load_backbone(out)
    report = {"profile": cfg.name, "data_dir": str(data_dir), "eval_split": "val" if val is not None else "train",
              "n_train_episodes": len(train), "n_val_episodes": 0 if val is None else len(val),
              "vae": vae_report, "backbone": bb_report,
              "params": {"vae": _count(vae_), "dit": _count(dit), "text_encoder": _count(text),
                         "total": _count(vae_) + _count(dit) + _count(text)},
              "seconds": time.time() - t0}
    if ddp.is_main():
        write_json(out / REPORT, report, indent=1)
    ddp.barrier()
    return report
