"""The backbone file format: kind-"vae" and kind-"backbone" checkpoint directories.

:func:`hapticwam.train.pretrain.pretrain` writes them (and trains the modules); everything
downstream reads them here, so models never import the training code::

    vae/        kind "vae":      the VAE, state keys "vae.*" (the :class:`VAEObjective` container)
    backbone/   kind "backbone": the frozen VAE ("vae.*"), the DiT ("dit.*") and the text encoder
                ("text.*") in one state dict (the :class:`BackboneObjective` container); config
                {"vae", "dit", "text", "flow"?} holds the dataclass / constructor arguments

The containers' ``forward`` is the pretraining loss, so the state-dict layout and the objective
stay one module and the keys of shipped checkpoints cannot drift.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import torch
from torch import nn

from hapticwam.checkpoint import CheckpointError, load_checkpoint, load_into, save_checkpoint
from hapticwam.data.clips import to_unit_range
from hapticwam.models.dit import DiT, DiTConfig, video_pretrain_loss
from hapticwam.models.flow import RectifiedFlow
from hapticwam.models.text import TextEncoder
from hapticwam.models.vae import CausalVideoVAE, VAEConfig

VAE_KIND = "vae"
BACKBONE_KIND = "backbone"


# --- containers (their state dicts are the file format) -----------------------------------------
class VAEObjective(nn.Module):
    """``forward(batch) -> (loss, metrics)`` for the VAE; batch {"rgb": (B, 13, H, W, 3) uint8,
    "gel": (G, H, W, 3) uint8 (optional)}."""

    def __init__(self, vae: CausalVideoVAE):
        super().__init__()
        self.vae = vae

    def forward(self, batch):
        loss_rgb, m_rgb = self.vae.loss(to_unit_range(batch["rgb"]))              # (B, 13, 3, H, W)
        metrics = {"rec_rgb": m_rgb["rec"], "kl_rgb": m_rgb["kl"], "psnr_rgb": m_rgb["psnr"]}
        loss = loss_rgb
        if "gel" in batch:
            loss_gel, m_gel = self.vae.loss(to_unit_range(batch["gel"])[:, None])  # (G, 1, 3, H, W)
            loss = loss + loss_gel
            metrics.update(rec_gel=m_gel["rec"], kl_gel=m_gel["kl"], psnr_gel=m_gel["psnr"])
        return loss, metrics


class BackboneObjective(nn.Module):
    """The frozen VAE + text encoder feeding the trainable DiT; batch {"rgb", "text": [str]}."""

    def __init__(self, vae: CausalVideoVAE, dit: DiT, text: TextEncoder, flow: RectifiedFlow = RectifiedFlow()):
        super().__init__()
        self.vae, self.dit, self.text, self.flow = vae, dit, text, flow
        self.vae.requires_grad_(False)

    def train(self, mode: bool = True):
        super().train(mode)
        self.vae.eval()                                                            # frozen: always eval
        return self

    @torch.no_grad()
    def latents(self, rgb: torch.Tensor) -> torch.Tensor:  # (B, 13, H, W, 3) uint8 -> (B, 4, C, h, w)
        return self.vae.encode(to_unit_range(rgb))[0]

    def forward(self, batch):
        z = self.latents(batch["rgb"]) if "latents" not in batch else batch["latents"]
        ctx = self.text(batch["text"])                                             # (B, L, text_dim)
        return video_pretrain_loss(self.dit, z, ctx, self.flow, generator=batch.get("generator"))


# --- configs --------------------------------------------------------------------------------------
def _from_dict(cls, d: dict):
    """A frozen config dataclass from its JSON dict (lists back to tuples where the field is a tuple)."""
    kw = {}
    for f in dataclasses.fields(cls):
        if f.name in d:
            v = d[f.name]
            kw[f.name] = tuple(v) if isinstance(v, list) else v
    return cls(**kw)


def text_config(text: TextEncoder) -> dict:
    """The constructor arguments of ``text`` (the "text" entry of a backbone config)."""
    return {"dim": text.dim, "max_tokens": text.max_tokens, "vocab_size": text.vocab_size, "seed": text.seed}


# --- reading and writing --------------------------------------------------------------------------
def _frozen(*mods: nn.Module) -> None:
    for m in mods:
        m.requires_grad_(False)
        m.eval()


def load_vae(ckpt_dir) -> tuple[CausalVideoVAE, dict]:
    """``(vae, meta)`` from a "vae" checkpoint directory (frozen, eval mode)."""
    state, config, _, meta = load_checkpoint(ckpt_dir, expected_kind=VAE_KIND)
    obj = VAEObjective(CausalVideoVAE(_from_dict(VAEConfig, config["vae"])))
    load_into(obj, state, str(ckpt_dir))
    _frozen(obj.vae)
    return obj.vae, {**meta, "config": config}


def load_backbone(ckpt_dir) -> tuple[CausalVideoVAE, DiT, TextEncoder, dict]:
    """``(vae, dit, text_encoder, meta)`` from ``out_dir`` of pretraining or its ``backbone/``.

    All three are frozen (``requires_grad=False``) and in eval mode; ``meta`` is the checkpoint
    meta plus ``"config"`` (the pretraining config) and ``"report"`` (the stage report).
    """
    d = Path(ckpt_dir)
    if (d / BACKBONE_KIND).is_dir() and not (d / "config.json").is_file():
        d = d / BACKBONE_KIND
    state, config, _, meta = load_checkpoint(d, expected_kind=BACKBONE_KIND)
    for k in ("vae", "dit", "text"):
        if k not in config:
            raise CheckpointError(f"{d}: backbone checkpoint config lacks {k!r} (expected vae, dit, text)")
    vae = CausalVideoVAE(_from_dict(VAEConfig, config["vae"]))
    dit = DiT(_from_dict(DiTConfig, config["dit"]))
    text = TextEncoder(**config["text"])
    obj = BackboneObjective(vae, dit, text, _from_dict(RectifiedFlow, config.get("flow", {})))
    load_into(obj, state, str(d))
    _frozen(vae, dit, text)
    return vae, dit, text, {**meta, "config": config, "report": meta["extra"].get("report")}


def save_backbone(out_dir: str | Path, vae: CausalVideoVAE, dit: DiT, text: TextEncoder | None = None,
                  extra: dict | None = None) -> None:
    """Write ``(vae, dit, text)`` as a kind-"backbone" checkpoint that :func:`load_backbone` reads
    (e.g. a random tiny backbone for tests; pretraining writes its own with the training config)."""
    text = text or TextEncoder(dim=dit.cfg.text_dim)
    config = {"vae": dataclasses.asdict(vae.cfg), "dit": dataclasses.asdict(dit.cfg), "text": text_config(text)}
    save_checkpoint(out_dir, BackboneObjective(vae, dit, text), kind=BACKBONE_KIND, config=config,
                    normalizers={}, extra=extra)
