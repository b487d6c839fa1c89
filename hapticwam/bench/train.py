"""``bench train``: the cost of one real training update of the teacher-sized model.

With ``--model auto`` (default) it measures the real teacher (:class:`hapticwam.models.wam.
HapticWAM`, ``student=False``) on a batch of windows cut from synthetic episodes: forward
(the full teacher objective, ACC two-pass included) + backward + gradient clipping + an AdamW
step on its trainable parameters (LoRA + new modules), as :class:`~hapticwam.train.trainer.
Trainer` does.  If the module is missing or does not construct, it falls back to the bare
backbone: the DiT of ``--size`` over the teacher layout (14 frames x 16 tokens = 224 tokens),
LoRA rank 16 applied, the structural attention mask, a rectified-flow velocity loss on the
generated frames, AdamW on the LoRA parameters.  The JSON says which (``"model"``).

Keys: ``updates_per_s``, ``seconds_per_update``, ``peak_rss_mb`` (``ru_maxrss``),
``params_trainable``, ``params_total``, ``threads``, ``size``, ``batch``, ``tokens``, ``model``,
``steps`` (timed), ``warmup_steps`` (untimed), ``bf16``, ``torch``.
"""
from __future__ import annotations

import argparse
import platform
import resource
import time

import torch
import torch.nn.functional as Fn

from hapticwam.configs import ModelConfig, TrainConfig
from hapticwam.models import layout as L
from hapticwam.models.dit import DIT_SIZES, DiT, dit_config
from hapticwam.models.flow import RectifiedFlow
from hapticwam.models.lora import apply_lora, lora_parameters

MODELS = ("auto", "wam_teacher", "dit_lora")


def add_parser(sub, parents) -> argparse.ArgumentParser:
    p = sub.add_parser("train", parents=parents, help="training updates per second of the teacher-sized model",
                       description=__doc__.splitlines()[0])
    p.add_argument("--size", default="tiny", choices=sorted(DIT_SIZES), help="DiT size (default tiny)")
    p.add_argument("--steps", type=int, default=10, help="timed updates (default 10)")
    p.add_argument("--warmup", type=int, default=1, help="untimed updates first (default 1)")
    p.add_argument("--batch", type=int, default=8, help="batch size (default 8, the paper's)")
    p.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    p.add_argument("--model", default="auto", choices=MODELS, help="what to train (default auto)")
    p.add_argument("--bf16", action="store_true", help="bfloat16 autocast (CPU: only with native bf16)")
    return p


# --- the two workloads ---------------------------------------------------------------------------
def _wam_teacher(size: str, batch: int):
    """(model, params, step_fn) for the real teacher on synthetic windows."""
    from hapticwam.data.episode import Episode
    from hapticwam.data.synthetic import synthetic_episode
    from hapticwam.data.windows import WindowSampler, collate
    from hapticwam.models.wam import HapticWAM

    model = HapticWAM(ModelConfig(dit_size=size), student=False)
    groups = model.param_groups(TrainConfig())
    eps = [Episode(*synthetic_episode(t, s, duration=8.0), None) for t, s in (("waffles", 0), ("egg", 1))]
    for i, e in enumerate(eps):
        e.meta["name"] = f"bench-{i}"
    sampler = WindowSampler(eps, seed=0)
    data = collate([sampler[i % len(sampler)] for i in range(batch)])
    g = torch.Generator().manual_seed(0)
    return model, groups, lambda: model(data, generator=g)[0]


def _dit_lora(size: str, batch: int):
    """(model, params, step_fn) for the LoRA-adapted DiT over the teacher layout."""
    g = torch.Generator().manual_seed(0)
    dit = DiT(dit_config(size, text_dim=ModelConfig().text_dim))
    apply_lora(dit, rank=ModelConfig().lora_rank, alpha=ModelConfig().lora_alpha)
    lay = L.Layout.teacher()
    mask = L.structural_mask(lay, dit.tokens_per_frame)                           # (224, 224)
    ft = lay.frame_types_tensor()
    gen = lay.generated
    x0 = torch.randn(batch, lay.n_frames, L.LATENT_C, L.LATENT_H, L.LATENT_W, generator=g)
    text = torch.randn(batch, 16, ModelConfig().text_dim, generator=g)
    flow = RectifiedFlow()

    def step():
        noise = torch.randn(x0[:, gen].shape, generator=g)
        tau = flow.sample_tau(batch, generator=g)                                  # (B,)
        frames = x0.clone()
        frames[:, gen] = flow.add_noise(x0[:, gen], noise, tau)
        tau_f = torch.zeros(batch, lay.n_frames)
        tau_f[:, gen] = tau[:, None]
        v, _ = dit(frames, tau_f, ft, text, attn_mask=mask)
        return Fn.mse_loss(v[:, gen].float(), flow.target(x0[:, gen], noise))
    return dit, [{"params": lora_parameters(dit), "lr": TrainConfig().lr_lora}], step


def run(args) -> dict:
    if args.steps < 1 or args.warmup < 0 or args.batch < 1:
        raise SystemExit(f"bench train: --steps must be >= 1, --warmup >= 0, --batch >= 1 "
                         f"(got {args.steps}, {args.warmup}, {args.batch})")
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    fallback = None
    kind = args.model
    if kind in ("auto", "wam_teacher"):
        try:
            model, groups, step_fn = _wam_teacher(args.size, args.batch)
            kind = "wam_teacher"
        except Exception as e:                                   # missing / not constructible yet
            if args.model == "wam_teacher":
                raise
            fallback = f"hapticwam.models.wam unavailable: {type(e).__name__}: {e}"
            kind = "dit_lora"
    if kind == "dit_lora":
        model, groups, step_fn = _dit_lora(args.size, args.batch)
    params = [p for gr in groups for p in gr["params"]]
    opt = torch.optim.AdamW(groups, weight_decay=TrainConfig().weight_decay)
    amp = args.bf16 and (torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported())
    model.train()

    def update():
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=amp):
            loss = step_fn()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, TrainConfig().grad_clip)
        opt.step()
        return float(loss.detach())

    for _ in range(args.warmup):
        update()
    t0 = time.perf_counter()
    losses = [update() for _ in range(args.steps)]
    dt = time.perf_counter() - t0
    tpf = dit_config(args.size).tokens_per_frame
    out = {"model": kind, "updates_per_s": args.steps / dt, "seconds_per_update": dt / args.steps,
           "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
           "params_trainable": sum(p.numel() for p in params),
           "params_total": sum(p.numel() for p in model.parameters()),
           "threads": torch.get_num_threads(), "size": args.size, "batch": args.batch,
           "tokens": L.Layout.teacher().n_frames * tpf, "steps": args.steps, "warmup_steps": args.warmup,
           "bf16": bool(amp), "final_loss": losses[-1], "torch": torch.__version__,
           "cpu": platform.processor() or platform.machine()}
    if fallback:
        out["fallback_reason"] = fallback
    return out
