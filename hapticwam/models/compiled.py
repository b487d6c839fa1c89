"""Compiled inference kernels for a HapticWAM's backbone (paper, Inference: "compiled kernels").

:class:`CompiledBackbone` snapshots a model's DiT for inference -- every LoRA layer merged into
one plain ``nn.Linear`` (``W + (alpha / r) B A``), the layout's position codes and structural
mask bias precomputed -- and compiles that frozen copy with ``torch.compile`` (TorchInductor,
weights frozen into the graph so the CPU backend can prepack them).  It is called exactly like
the backbone inside :meth:`hapticwam.models.wam.HapticWAM.denoise` (pass it as ``backbone=`` to
:meth:`~hapticwam.models.wam.HapticWAM.sample`) and computes the same function, to float
rounding (about 1e-5; tested).

What it does not cover it hands to the eager backbone: autograd, a batch size other than the
one it was compiled for (e.g. the smaller self-generated sample of a first replan), no ACC key
bias, or another mask / frame layout.  Compiling takes tens of seconds per batch size on a CPU
(``warmup_s``), so it is opt-in (``PolicyConfig.compile``).  The weights are a snapshot: if the
model's parameters change afterwards (training, ``load_state_dict``), the next call raises
instead of silently running the old weights.

Measured in ``python -m hapticwam.bench replan --compile`` (the eager policy in the same run).
"""
from __future__ import annotations

import copy
import time

import torch
from torch import nn

from hapticwam.models.lora import merge_lora_


class _FrozenDiT(nn.Module):
    """DiT forward for one frame layout, with the data-dependent parts (position codes from the
    frame types, the mask's -inf bias) computed once: what ``torch.compile`` traces."""

    def __init__(self, dit: nn.Module, frame_types: torch.Tensor, attn_mask: torch.Tensor):
        super().__init__()
        self.dit = copy.deepcopy(dit)                       # frozen snapshot, LoRA folded into plain linears
        merge_lora_(self.dit)
        self.dit.eval().requires_grad_(False)
        with torch.no_grad():
            pos = self.dit.embed_positions(frame_types)                            # (F, T, W)
            N = attn_mask.shape[0]
            base = self.dit._attn_biases(1, N, attn_mask, None, None, pos.dtype, pos.device)[0]  # (1, 1, N, N)
        self.register_buffer("pos", pos, persistent=False)
        self.register_buffer("mask_bias", base, persistent=False)

    def forward(self, frames, tau, text, key_bias, key_bias_scale):
        d = self.dit
        B, F = frames.shape[:2]
        x = d.patchify(frames) + self.pos[None]                                    # (B, F, T, W)
        c = d.t_embedder(tau.reshape(-1)).view(B, F, d.width)                      # (B, F, W)
        kb = key_bias[:, None, None, :]                                            # (B, 1, 1, N)
        for l, block in enumerate(d.blocks):
            x, _ = block.forward_reference(x, block.modulation(c), text, self.mask_bias + key_bias_scale[l] * kb)
        return d.unpatchify(d.final_layer(x, c)), x                                # velocity, hidden


def _fingerprint(model: nn.Module) -> tuple:
    return tuple((id(p), p._version) for p in model.parameters())


class CompiledBackbone:
    """``CompiledBackbone(model, batch)``: ``model.backbone`` compiled for ``batch`` samples of the
    model's layout (module docstring).  ``warmup=True`` compiles now (``warmup_s``) instead of
    at the first call."""

    def __init__(self, model, batch: int, warmup: bool = True, mode: str | None = None):
        if batch < 1:
            raise ValueError(f"CompiledBackbone: batch must be >= 1, got {batch}")
        self.model, self.batch = model, int(batch)
        self.eager = model.backbone
        self.frame_types, self.attn_mask = model.frame_types, model.attn_mask
        self._fingerprint = _fingerprint(model.backbone)
        self.frozen = _FrozenDiT(model.backbone, model.frame_types, model.attn_mask)
        self._fn = torch.compile(self.frozen, dynamic=False, mode=mode)
        self.calls = {"compiled": 0, "eager": 0}
        self.warmup_s = 0.0
        if warmup:
            self.warmup()

    def warmup(self) -> float:
        """Compile (one call on zeros of the compiled shape); returns and stores the seconds."""
        d, F, N = self.eager, len(self.frame_types), self.attn_mask.shape[0]
        dev, dtype = self.attn_mask.device, self.frozen.pos.dtype
        args = (torch.zeros(self.batch, F, d.latent_channels, *d.latent_hw, device=dev, dtype=dtype),
                torch.zeros(self.batch, F, device=dev, dtype=dtype),
                torch.zeros(self.batch, self.model.text.max_tokens, d.cfg.text_dim, device=dev, dtype=dtype),
                torch.zeros(self.batch, N, device=dev, dtype=dtype),
                torch.zeros(d.depth, device=dev, dtype=dtype))
        t0 = time.perf_counter()
        with torch.no_grad():
            self._call(*args)
        self.warmup_s = time.perf_counter() - t0
        return self.warmup_s

    def _call(self, frames, tau, text, key_bias, key_bias_scale):
        import torch._inductor.config as inductor_config
        with inductor_config.patch(freezing=True):
            return self._fn(frames, tau, text, key_bias, key_bias_scale)

    def __call__(self, frames, tau, frame_types, text, attn_mask=None, key_bias=None, key_bias_scale=None,
                 return_attn=False, mod_offsets=None):
        if _fingerprint(self.eager) != self._fingerprint:
            raise RuntimeError("CompiledBackbone: the model's backbone parameters changed after compiling; "
                               "build a new CompiledBackbone (or a new policy) for the new weights")
        usable = (not torch.is_grad_enabled() and not return_attn and frames.shape[0] == self.batch
                  and key_bias is not None and key_bias_scale is not None
                  and frame_types is self.frame_types and attn_mask is self.attn_mask
                  and text.shape[0] == self.batch and mod_offsets is None)     # state FiLM: eager
        if not usable:
            self.calls["eager"] += 1
            return self.eager(frames, tau, frame_types, text, attn_mask=attn_mask, key_bias=key_bias,
                              key_bias_scale=key_bias_scale, return_attn=return_attn, mod_offsets=mod_offsets)
        self.calls["compiled"] += 1
        return self._call(frames, tau, text, key_bias, key_bias_scale)
