"""HapticWAM: the world-action model of the paper's Method, one class for the teacher and the student.

A frozen VAE and video DiT, adapted by LoRA, denoise the sequence of Eq. (3, layout) by rectified
flow, Eqs. (4)-(6); HHT, Eq. (7), ACC, Eqs. (14)-(20), and the contact heads, Eqs. (9)-(10), are
the trainable parts, and the student (12 frames instead of 14) owns no tactile parameters at all.
The objective, Eq. (13), is :mod:`~hapticwam.models.wam_loss`'s, sampling
:mod:`~hapticwam.models.wam_sample`'s, the observation batch :mod:`~hapticwam.models.wam_obs`'s.
"""
from __future__ import annotations

import copy
import dataclasses
from pathlib import Path
from typing import Mapping

import torch
from torch import nn

from hapticwam.configs import LEGACY_MODEL_KEYS, ModelConfig
from hapticwam.data import schema
from hapticwam.data.tasks import checkpoint_tasks, get_task, model_tasks
from hapticwam.models import backbone as backbone_format
from hapticwam.models import layout as L
from hapticwam.models.acc import ACC, ACCOutput, mean_abs_field_change, noisy_package_summary, package_summary
from hapticwam.models.backbone import text_config
from hapticwam.models.contact_codec import ACTION_REPRS, PACKAGE_KEYS, CodecScales, ContactCodec, encode_action_rows
from hapticwam.models.dit import DiT, DiTConfig, dit_config
from hapticwam.models.flow import RectifiedFlow
from hapticwam.models.heads import ContactHeads
from hapticwam.models.hht import HHTNorm, HapticTokenizer
from hapticwam.models.layout import N_GEN
from hapticwam.models.locator import FEATURE_DIM as LOCATOR_DIM
from hapticwam.models.locator import OFFSET_SCALE_M as LOCATOR_OFFSET_M
from hapticwam.models.locator import ObjectLocator
from hapticwam.models.lora import apply_lora, lora_parameters
from hapticwam.models.readout import ActionReadout
from hapticwam.models.text import TextEncoder
from hapticwam.models.vae import CausalVideoVAE, VAEConfig
from hapticwam.models.wam_loss import teacher_loss
from hapticwam.models.wam_obs import TACTILE_KEYS, ObsEncoding, images_to_unit, randn, resize_fields
from hapticwam.models.wam_sample import SampleOutput, sample_candidates

PREV_ROWS = 16                    # rows of the previous executed chunk in every observation
# standardisation of the privileged object position (ModelConfig.privileged_object): the start
# region's centre and about its spread (sim.scene.START_CENTER, sim.tasks.START_JITTER)
PRIV_OBJ_MEAN = torch.tensor([0.30, -0.14, 0.03])
PRIV_OBJ_STD = torch.tensor([0.03, 0.03, 0.02])


# --- backbone directories -------------------------------------------------------------------

def _dataclass_from_dict(cls, d: Mapping):
    """``cls(**d)`` with JSON lists turned back into tuples and unknown keys rejected."""
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - names)
    if unknown:
        raise ValueError(f"{cls.__name__}: unknown config keys {unknown}")
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


def load_backbone(backbone_dir: str | Path) -> tuple[CausalVideoVAE, DiT, TextEncoder]:
    """The frozen ``(vae, dit, text_encoder)`` of a backbone directory (its ``out_dir`` or
    ``out_dir/backbone``; :func:`hapticwam.models.backbone.load_backbone` without the meta)."""
    vae, dit, text, _ = backbone_format.load_backbone(backbone_dir)
    return vae, dit, text


# --- the model --------------------------------------------------------------------------------

class HapticWAM(nn.Module):
    """Teacher (``student=False``) or student world-action model.

    ``vae`` / ``dit`` / ``text``: the pretrained frozen backbone and its text encoder (copied;
    default: freshly built from ``cfg`` for a later ``load_state_dict``).  ``cfg.text_dim``
    follows the DiT's text width.  ``action_repr`` (default ``cfg.action_repr``; the legacy
    ``action_residual=True`` means ``"residual"``): what the action frames carry, see
    :func:`~hapticwam.models.contact_codec.encode_action_rows`.
    """

    def __init__(self, cfg: ModelConfig, student: bool, codec_scales: CodecScales | None = None,
                 hht_norm: HHTNorm | None = None, vae: CausalVideoVAE | None = None,
                 dit: DiT | None = None, text: TextEncoder | None = None, acc_inner_steps: int = 2,
                 flow: RectifiedFlow | None = None, action_residual: bool | None = None,
                 action_repr: str | None = None, tasks=None):
        super().__init__()
        # the task names of task_id (text, locator one-hot, readout), in order; the checkpoint stores them
        self.tasks = model_tasks(tasks)
        self.task_texts = tuple(get_task(t).text for t in self.tasks)
        if acc_inner_steps < 1:
            raise ValueError(f"HapticWAM: acc_inner_steps must be >= 1, got {acc_inner_steps}")
        dit = copy.deepcopy(dit) if dit is not None else DiT(dit_config(cfg.dit_size, text_dim=cfg.text_dim))
        vae = copy.deepcopy(vae) if vae is not None else CausalVideoVAE(VAEConfig(base_channels=cfg.vae_base_channels))
        if (dit.latent_channels, tuple(dit.latent_hw)) != (L.LATENT_C, (L.LATENT_H, L.LATENT_W)):
            raise ValueError(f"HapticWAM needs a DiT over ({L.LATENT_C}, {L.LATENT_H}, {L.LATENT_W}) latents")
        self.cfg = dataclasses.replace(cfg, text_dim=dit.cfg.text_dim)
        if action_repr is None:
            action_repr = cfg.action_repr if action_residual is None else ("residual" if action_residual else "delta")
        if action_repr not in ACTION_REPRS:
            raise ValueError(f"HapticWAM: action_repr must be one of {ACTION_REPRS}, got {action_repr!r}")
        self.student, self.acc_inner_steps, self.action_repr = student, acc_inner_steps, action_repr
        self.codec_scales, self.hht_norm = codec_scales or CodecScales(), hht_norm or HHTNorm()
        self.codec = ContactCodec(self.codec_scales)
        self.flow = flow or RectifiedFlow(logit_mean=cfg.tau_logit_mean)
        self.layout = L.Layout.student() if student else L.Layout.teacher()
        self.n_obs = len(self.layout.obs)

        self.vae = vae.requires_grad_(False)
        self.backbone = dit
        apply_lora(self.backbone, rank=cfg.lora_rank, alpha=cfg.lora_alpha)   # freezes the base
        # the frame-type embeddings of the frames the backbone never saw in pretraining (proprio,
        # gel, mechanics, contact, action) would otherwise stay at their random init: trained
        self.backbone.type_embed.weight.requires_grad_(True)
        self.text = copy.deepcopy(text) if text is not None else TextEncoder(dim=self.cfg.text_dim)
        if self.text.dim != self.cfg.text_dim:
            raise ValueError(f"HapticWAM: text encoder dim {self.text.dim} != DiT text_dim {self.cfg.text_dim}")
        T, W = dit.tokens_per_frame, dit.width
        self.patch = int(round((L.LATENT_H * L.LATENT_W / T) ** 0.5))
        # frozen object locator (pretrained apart; its weights come with set_locator or the checkpoint)
        self.locator = ObjectLocator(tasks=self.tasks).requires_grad_(False) if cfg.object_locator else None
        self.hht = HapticTokenizer(self.hht_norm, tactile=not student, hidden=cfg.hht_width,
                                   wrench_dim=cfg.hht_width, mech_width=cfg.hht_width,
                                   extra_dim=LOCATOR_DIM if (cfg.object_locator or cfg.privileged_object) else 0)
        # state context tokens (ModelConfig.state_tokens): [robot state, previous chunk, locator] -> n tokens
        n_ctx_in = (schema.ROBOT_STATE_DIM + PREV_ROWS * schema.ACTION_DIM
                    + (LOCATOR_DIM if (cfg.object_locator or cfg.privileged_object) else 0))
        self.state_ctx = (nn.Sequential(nn.Linear(n_ctx_in, 2 * cfg.hht_width), nn.GELU(),
                                        nn.Linear(2 * cfg.hht_width, cfg.state_tokens * self.cfg.text_dim))
                          if cfg.state_tokens else None)
        self.state_ctx_norm = nn.LayerNorm(self.cfg.text_dim) if cfg.state_tokens else None
        # state FiLM (ModelConfig.state_film): the same state vector -> an embedding -> per block a
        # zero-initialised map to an offset of the generated frames' adaLN modulation (shift, scale,
        # gate) beside the frozen one, so training starts from the model without it
        self.state_film = self.film_maps = None
        if cfg.state_film:
            E = 2 * cfg.hht_width
            self.state_film = nn.Sequential(nn.Linear(n_ctx_in, E), nn.GELU(), nn.Linear(E, E), nn.GELU())
            self.film_maps = nn.ModuleList([nn.Linear(E, 9 * W) for _ in range(dit.depth)] + [nn.Linear(E, 2 * W)])
            for lin in self.film_maps:
                nn.init.zeros_(lin.weight)
                nn.init.zeros_(lin.bias)
        self.acc = ACC(tokens_per_frame=T, depth=dit.depth, vis_dim=self.patch ** 2 * L.LATENT_C,
                       wrench_dim=cfg.hht_width, hidden=cfg.acc_hidden, tactile=not student,
                       norm=self.hht_norm)
        self.heads = ContactHeads(W)
        self.readout: ActionReadout | None = None     # attach_readout (hapticwam.train.readout)
        self.register_buffer("frame_types", self.layout.frame_types_tensor(), persistent=False)   # (F,)
        self.register_buffer("attn_mask", L.structural_mask(self.layout, T), persistent=False)   # (N, N)
        self.register_buffer("mech_scale", torch.tensor(self.hht_norm.mech_scale), persistent=False)
        self.sl_video = slice(0, L.N_VIDEO)                     # index ranges in the generated block
        self.sl_contact = slice(L.N_VIDEO, L.N_VIDEO + L.N_CONTACT)
        self.sl_action = slice(L.N_VIDEO + L.N_CONTACT, N_GEN)

    def action_loss(self, sq: torch.Tensor) -> torch.Tensor:
        """Per-sample mean of squared errors ``sq (B, 4, 16, 8, 8)`` on the action frames, the
        gripper channels weighted by ``ModelConfig.grip_loss_weight`` (mean weight 1) -> ``(B,)``."""
        if self.cfg.grip_loss_weight == 1.0:
            return sq.flatten(1).mean(1)
        w = self.codec.action_channel_weights(self.cfg.grip_loss_weight).to(sq.device, sq.dtype)
        return (sq * w[None, None, :, None, None]).flatten(1).mean(1)

    def noisy_history(self, prev_chunk: torch.Tensor) -> torch.Tensor:
        """``prev_chunk (B, 16, 7)`` with Gaussian noise on its pose deltas (``cfg.history_noise``
        m on position, the same number in rad on rotation; the aperture column untouched)."""
        noise = torch.randn_like(prev_chunk[..., :6]) * self.cfg.history_noise
        return torch.cat([prev_chunk[..., :6] + noise, prev_chunk[..., 6:]], -1)

    # --- bookkeeping ----------------------------------------------------------------------
    def attach_readout(self, readout: ActionReadout | None) -> None:
        """Read every candidate's actions with ``readout`` (frozen; None: back to the flow's own)."""
        if readout is not None:
            if readout.tasks != self.tasks:
                raise ValueError(f"HapticWAM.attach_readout: the readout's tasks {readout.tasks} "
                                 f"!= the model's {self.tasks}")
            readout = readout.to(self.device).eval().requires_grad_(False)
        self.readout = readout

    def set_locator(self, locator: ObjectLocator) -> None:
        """Load a trained :class:`ObjectLocator`'s weights (frozen); the model must have one."""
        if self.locator is None:
            raise ValueError("HapticWAM.set_locator: this model has no object locator (ModelConfig.object_locator)")
        if locator.cfg != self.locator.cfg:
            raise ValueError(f"HapticWAM.set_locator: locator config {locator.cfg} != expected {self.locator.cfg}")
        if locator.tasks != self.tasks:
            raise ValueError(f"HapticWAM.set_locator: the locator's tasks {locator.tasks} != the model's {self.tasks}")
        self.locator.load_state_dict(locator.state_dict(), strict=True)
        self.locator.eval().requires_grad_(False)

    @property
    def device(self) -> torch.device:
        return self.attn_mask.device

    def param_groups(self, cfg_train) -> list[dict]:
        """Two AdamW groups: LoRA at ``lr_lora``, the new modules (HHT, ACC, heads) at ``lr_new``."""
        lora = lora_parameters(self.backbone)
        ids = {id(p) for p in lora}
        new = [p for p in self.parameters() if p.requires_grad and id(p) not in ids]
        return [{"params": lora, "lr": cfg_train.lr_lora, "name": "lora"},
                {"params": new, "lr": cfg_train.lr_new, "name": "new"}]

    def report_params(self) -> tuple[int, int]:
        """(trainable, total) parameter counts."""
        return (sum(p.numel() for p in self.parameters() if p.requires_grad),
                sum(p.numel() for p in self.parameters()))

    def checkpoint_config(self) -> dict:
        return {"model": dataclasses.asdict(self.cfg), "student": self.student, "tasks": list(self.tasks),
                "acc_inner_steps": self.acc_inner_steps, "action_repr": self.action_repr,
                "action_residual": self.action_repr == "residual", "flow": dataclasses.asdict(self.flow),
                "backbone": {"vae": dataclasses.asdict(self.vae.cfg), "dit": dataclasses.asdict(self.backbone.cfg),
                             "text": text_config(self.text)},
                **({"readout": self.readout.config_dict()} if self.readout is not None else {})}

    def normalizers(self) -> dict:
        return {"codec": self.codec_scales.to_dict(), "hht": self.hht_norm.to_dict()}

    # --- encoders -------------------------------------------------------------------------
    @torch.no_grad()
    def encode_video(self, rgb: torch.Tensor) -> torch.Tensor:
        """uint8 clip ``(B, 13, H, W, 3)`` -> frozen VAE latents ``(B, 4, 16, 8, 8)`` (cond + 3 future)."""
        B, T = rgb.shape[:2]
        x = images_to_unit(rgb.flatten(0, 1), L.RGB_SIZE).unflatten(0, (B, T))        # (B, 13, 3, 64, 64)
        return self.vae.encode(x)[0]

    @torch.no_grad()
    def encode_image(self, img: torch.Tensor) -> torch.Tensor:
        """uint8 ``(M, H, W, 3)`` -> ``(M, 16, 8, 8)`` (the first causal latent)."""
        return self.vae.encode_image(images_to_unit(img, L.RGB_SIZE))

    def text_embedding(self, task_id: torch.Tensor) -> torch.Tensor:  # (B,) -> (B, L, text_dim)
        texts = [self.task_texts[int(i)] for i in task_id.reshape(-1).tolist()]
        return self.text.encode(texts)

    def encode_observation(self, batch: Mapping, rgb0: torch.Tensor | None = None) -> ObsEncoding:
        """Observation frames from a (tensor) batch; ``rgb0 (B, 16, 8, 8)`` if already encoded.
        ``batch["rgb"]`` may be the current frame ``(B, H, W, 3)`` or a clip ``(B, T, H, W, 3)``."""
        if rgb0 is None:
            rgb = batch["rgb"]
            rgb0 = self.encode_image(rgb[:, 0] if rgb.dim() == 5 else rgb)
        gel_lat = fields = state = change = None
        if not self.student:
            missing = [k for k in TACTILE_KEYS if k not in batch]
            if missing:
                raise ValueError(f"the teacher needs tactile observations; batch lacks {missing}")
            gel = batch["gel"]                                                 # (B, 2, Hg, Wg, 3)
            B = gel.shape[0]
            gel_lat = self.encode_image(gel.flatten(0, 1)).unflatten(0, (B, 2))   # (B, 2, 16, 8, 8)
            fields = resize_fields(batch["fields"])                           # (B, 2, 8, 36, 48)
            state = batch["contact_state"].float()                             # (B, 2, 11)
            change = mean_abs_field_change(batch["fields"], batch["fields_prev"], self.mech_scale)
        prev_chunk = batch["prev_chunk"].float()
        if self.training and self.cfg.history_noise > 0.0:      # the input only (ModelConfig.history_noise)
            prev_chunk = self.noisy_history(prev_chunk)
        extra = None
        if self.locator is not None:
            if self.cfg.locator_frame == "start":
                if "rgb_start" not in batch:
                    raise ValueError("this HapticWAM's locator reads the episode's first frame "
                                     "(ModelConfig.locator_frame='start'); batch lacks rgb_start")
                rgb = batch["rgb_start"]
            else:
                rgb = batch["rgb"]
            with torch.no_grad():
                extra = self.locator.features(rgb[:, 0] if rgb.dim() == 5 else rgb, batch["task_id"],
                                              batch["robot_state"][:, :3])             # (B, 6)
        elif self.cfg.privileged_object:
            if "object_pos" not in batch:
                raise ValueError("this HapticWAM reads the privileged object position; batch lacks object_pos")
            pos = batch["object_pos"].float()                                        # (B, 3) m
            extra = torch.cat([(pos - PRIV_OBJ_MEAN.to(pos)) / PRIV_OBJ_STD.to(pos),
                               (pos - batch["robot_state"][:, :3].float()) / LOCATOR_OFFSET_M], 1)  # (B, 6)
        hht = self.hht(rgb0, batch["robot_state"].float(), batch["wrench_hist"].float(), prev_chunk,
                       gel_lat, fields, state, extra)
        text = self.text_embedding(batch["task_id"]).to(rgb0.device)                     # (B, L, text_dim)
        film = None
        pr = self.hht.proprio
        parts = [(batch["robot_state"].float() - pr.robot_offset) / pr.robot_scale, pr.normalize_chunk(prev_chunk)]
        if extra is not None:
            parts.append(extra.float())
        state_vec = torch.cat(parts, 1).clamp(-10.0, 10.0)
        if self.state_ctx is not None or self.state_film is not None:
            if self.state_ctx is not None:
                ctx = self.state_ctx(state_vec)
                ctx = self.state_ctx_norm(ctx.view(ctx.shape[0], self.cfg.state_tokens, -1))  # (B, n, text_dim)
                text = torch.cat([text, ctx.to(text.dtype)], 1)
            if self.state_film is not None:
                film = self.state_film(state_vec)                                        # (B, E)
        return ObsEncoding(hht.obs_frames(), hht.wrench_vec, change, prev_chunk, text, film, state_vec)

    def patch_tokens(self, obs_frames: torch.Tensor) -> torch.Tensor:
        """ACC's conditioning tokens: observation latents cut into the backbone's patches,
        ``(B, n_obs, 16, 8, 8) -> (B, N, p*p*16)`` with zeros on the generated frames."""
        B, n = obs_frames.shape[:2]
        p = self.patch
        x = obs_frames.unflatten(3, (L.LATENT_H // p, p)).unflatten(5, (L.LATENT_W // p, p))
        x = x.permute(0, 1, 3, 5, 4, 6, 2).reshape(B, n, -1, p * p * L.LATENT_C)   # (B, n, T, p*p*C)
        full = x.new_zeros(B, self.layout.n_frames, x.shape[2], x.shape[3])
        full[:, self.layout.obs] = x
        return full.flatten(1, 2)                                              # (B, N, p*p*C)

    def run_acc(self, obs: ObsEncoding, prev_summary: torch.Tensor) -> ACCOutput:
        """ACC from the observations and the previous-package summary ``(B, SUMMARY_DIM)``."""
        return self.acc(obs.wrench_vec, self.patch_tokens(obs.frames), obs.prev_chunk, prev_summary,
                        obs.tactile_change)

    @torch.no_grad()
    def two_pass_summary(self, obs: ObsEncoding, x0_contact: torch.Tensor,
                         generator: torch.Generator | None = None) -> torch.Tensor:
        """Pass one of ACC's two-pass training (the teacher's :meth:`forward`, the student's HID
        step and the frozen teacher's HID targets): a gradient-free sample of ``acc_inner_steps``
        Euler steps, its ACC fed the noisy ground-truth summary of ``x0_contact (B, 3, 16, 8, 8)``;
        returns the previous-package summary ``c̄ (B, SUMMARY_DIM)`` that pass two's ACC reads."""
        B, dev = x0_contact.shape[0], x0_contact.device
        inner = noisy_package_summary(x0_contact, self.codec, generator=generator)
        acc1 = self.run_acc(obs, inner)
        first, _ = self.integrate(obs, acc1, randn((B, N_GEN) + tuple(x0_contact.shape[2:]), generator, dev),
                                  self.acc_inner_steps)
        return package_summary(first[:, self.sl_contact], self.codec)

    # --- the denoiser ---------------------------------------------------------------------
    def denoise(self, obs: ObsEncoding, x_gen: torch.Tensor, tau: torch.Tensor,
                acc_out: ACCOutput | None, tau_gen: torch.Tensor | None = None, backbone=None,
                full_hidden: bool = False):
        """Velocity of the generated frames.

        ``x_gen (B, 10, 16, 8, 8)`` noisy video | contact | action frames at noise level
        ``tau (B,)`` (or per generated frame ``tau_gen (B, 10)``); ``acc_out`` None disables
        the ACC key bias; ``backbone``: a stand-in for ``self.backbone`` with its call signature
        (e.g. :class:`hapticwam.models.compiled.CompiledBackbone`).  Returns ``v (B, 10, 16, 8, 8)``
        and the contact-frame hidden states ``h^c (B, 3, T, width)`` (``full_hidden``: every
        frame's, ``(B, F, T, width)``).
        """
        B = x_gen.shape[0]
        frames = torch.cat([obs.frames, x_gen], 1)                             # (B, F, 16, 8, 8)
        tg = tau[:, None].expand(B, N_GEN) if tau_gen is None else tau_gen
        tau_f = torch.cat([tg.new_zeros(B, self.n_obs), tg], 1)                # (B, F), observations clean
        kb = ks = None
        if acc_out is not None:
            kb, ks = acc_out.key_bias, acc_out.key_bias_scale
        net = self.backbone if backbone is None else backbone
        offsets = None
        if obs.film is not None:                     # state FiLM on the generated frames only
            offsets = []
            for lin in self.film_maps:
                o = lin(obs.film)                                                  # (B, 9W | 2W)
                offsets.append(torch.cat([o.new_zeros(B, self.n_obs, o.shape[1]),
                                          o[:, None].expand(B, N_GEN, o.shape[1])], 1))   # (B, F, .)
        v, hidden = net(frames, tau_f.to(frames.dtype), self.frame_types, obs.text,
                        attn_mask=self.attn_mask, key_bias=kb, key_bias_scale=ks, mod_offsets=offsets)
        if full_hidden:
            return v[:, self.n_obs:], hidden
        c = self.n_obs + L.N_VIDEO
        return v[:, self.n_obs:], hidden[:, c:c + L.N_CONTACT]

    def integrate(self, obs: ObsEncoding, acc_out: ACCOutput | None, noise: torch.Tensor, n_steps: int,
                  zero_contact: bool = False, backbone=None, first_pooled: bool = False):
        """Euler from τ = 1 (``noise (B, 10, 16, 8, 8)``) to τ = 0.  Returns the sample and the
        contact hidden states of the last step (``first_pooled``: also the first pass's hidden
        states of every frame averaged over its tokens, ``(B, F, width)``, the readout's input).
        ``zero_contact`` holds the contact frames at the zero package as clean (τ = 0)
        conditioning throughout.  The Euler loop is :meth:`RectifiedFlow.sample`'s."""
        keep = torch.ones(N_GEN, dtype=noise.dtype, device=noise.device)
        if zero_contact:
            keep[self.sl_contact] = 0.0
        keep_x = keep[None, :, None, None, None]
        c = self.n_obs + L.N_VIDEO
        seen = {}

        def velocity(x, tau):
            v, h = self.denoise(obs, x, tau, acc_out, tau_gen=tau[:, None] * keep[None], backbone=backbone,
                                full_hidden=first_pooled)
            return v * keep_x, h

        def on_hidden(i, h):
            if first_pooled:
                if i == 0:
                    seen["pooled"] = h.mean(2)
                h = h[:, c:c + L.N_CONTACT]
            seen["h"] = h

        x = self.flow.sample(velocity, noise * keep_x, n_steps, on_hidden=on_hidden)
        h, pooled = seen.get("h"), seen.get("pooled")
        return (x, h, pooled) if first_pooled else (x, h)

    @property
    def action_residual(self) -> bool:
        return self.action_repr == "residual"

    # --- training -------------------------------------------------------------------------
    def targets(self, b: Mapping) -> tuple[torch.Tensor, torch.Tensor]:
        """Clean generated frames ``x0 (B, 10, 16, 8, 8)`` (future video latents, packed
        package -- the zero package where ``has_tactile`` is 0 --, packed actions in the model's
        ``action_repr``, :func:`encode_action_rows`) and the conditioning latent ``(B, 16, 8, 8)``."""
        lat = self.encode_video(b["rgb"])                                      # (B, 4, 16, 8, 8)
        contact = self.codec.pack({k: b[k] for k in PACKAGE_KEYS})            # (B, 3, 16, 8, 8)
        has_t = b["has_tactile"].float().reshape(-1, 1, 1, 1, 1) > 0
        contact = torch.where(has_t, contact, torch.zeros_like(contact))
        actions = self.codec.pack_actions(encode_action_rows(b["actions"].float(), b["prev_chunk"].float(),
                                                             self.action_repr))
        return torch.cat([lat[:, 1:], contact, actions], 1), lat[:, 0]

    def forward(self, batch: Mapping, generator: torch.Generator | None = None):
        """Teacher objective, Eq. (13, teacher-loss), on a window batch -> ``(loss, metrics)``
        (:func:`~hapticwam.models.wam_loss.teacher_loss`)."""
        return teacher_loss(self, batch, generator)

    # --- inference ------------------------------------------------------------------------
    def sample(self, obs_batch: Mapping, n_candidates: int = 4, n_steps: int = 10,
               prev_package: torch.Tensor | None = None, zero_contact: bool = False,
               zero_acc: bool = False, generator: torch.Generator | None = None, backbone=None) -> SampleOutput:
        """K candidate chunks per observation, one batched forward per Euler step, no gradient
        (:func:`~hapticwam.models.wam_sample.sample_candidates`, which documents the arguments)."""
        return sample_candidates(self, obs_batch, n_candidates, n_steps, prev_package, zero_contact, zero_acc,
                                 generator, backbone)


# --- student initialisation and checkpoints -----------------------------------------------------

def student_from_teacher(teacher: HapticWAM) -> HapticWAM:
    """A student initialised from the teacher: every student tensor (backbone + LoRA, VAE, text,
    proprio encoder, ACC parts both have, heads) is copied; tactile modules do not exist."""
    if teacher.student:
        raise ValueError("student_from_teacher: got a student")
    student = HapticWAM(teacher.cfg, student=True, codec_scales=teacher.codec_scales, hht_norm=teacher.hht_norm,
                        vae=CausalVideoVAE(teacher.vae.cfg), dit=DiT(teacher.backbone.cfg),
                        text=TextEncoder(**text_config(teacher.text)), acc_inner_steps=teacher.acc_inner_steps,
                        flow=teacher.flow, action_repr=teacher.action_repr, tasks=teacher.tasks).to(teacher.device)
    t_state = teacher.state_dict()
    s_state = student.state_dict()
    missing = [k for k in s_state if k not in t_state or t_state[k].shape != s_state[k].shape]
    if missing:
        raise RuntimeError(f"student_from_teacher: teacher lacks student tensors {missing}")
    student.load_state_dict({k: t_state[k] for k in s_state}, strict=True)
    return student


def wam_from_checkpoint(state_dict: Mapping[str, torch.Tensor], config: Mapping, normalizers: Mapping) -> HapticWAM:
    """Rebuild a teacher/student from ``save_checkpoint`` contents."""
    bb = config["backbone"]
    # a checkpoint saved before the policy section (the shipped teacher / student) records the
    # replan's n_candidates / flow_steps in its model config: dropped here, exactly these keys
    # (PolicyConfig.from_checkpoint reads them); any other unknown key is still refused
    mcfg = {k: v for k, v in config["model"].items() if k not in LEGACY_MODEL_KEYS}
    model = HapticWAM(_dataclass_from_dict(ModelConfig, mcfg), student=bool(config["student"]),
                      codec_scales=CodecScales.from_dict(normalizers["codec"]),
                      hht_norm=HHTNorm.from_dict(normalizers["hht"]),
                      vae=CausalVideoVAE(_dataclass_from_dict(VAEConfig, bb["vae"])),
                      dit=DiT(_dataclass_from_dict(DiTConfig, bb["dit"])),
                      text=TextEncoder(**bb["text"]) if "text" in bb else None,
                      acc_inner_steps=int(config.get("acc_inner_steps", 2)),
                      # a checkpoint without the key predates relative actions: absolute ones
                      action_repr=config.get("action_repr") or ("residual" if config.get("action_residual") else "delta"),
                      flow=_dataclass_from_dict(RectifiedFlow, config["flow"]) if "flow" in config else None,
                      tasks=checkpoint_tasks(config))
    if config.get("readout"):
        model.attach_readout(ActionReadout.from_config(config["readout"]))
    model.load_state_dict(dict(state_dict), strict=True)
    return model


def load_wam(ckpt_dir: str | Path, expected_kind: str | None = None) -> HapticWAM:
    """A teacher ("teacher") or student ("student") checkpoint directory -> the model."""
    from hapticwam.checkpoint import load_checkpoint
    state, config, normalizers, _ = load_checkpoint(ckpt_dir, expected_kind=expected_kind)
    return wam_from_checkpoint(state, config, normalizers)
