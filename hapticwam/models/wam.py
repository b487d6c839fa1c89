"""HapticWAM: the world-action model that composes every model module (teacher and student).

One class for both policies (paper, Method):

* frozen VAE + frozen video DiT (``load_backbone``), adapted by rank-r LoRA (``apply_lora``);
* frozen task-text encoder; HHT (teacher: gel + mechanics + proprio frames, student: proprio
  only -- the student owns no tactile parameters at all); ACC; contact readout heads;
* the deterministic contact codec packs targets into latent frames and unpacks samples.

Sequence (``layout.py``): ``[obs | video x3 | contact x3 | action x4]``, 14 frames for the
teacher, 12 for the student.  Observation frames are clean (τ = 0); the ten generated frames
share one noise level τ per sample (rectified flow, ``flow.py``).

Training (:meth:`HapticWAM.forward`) implements the teacher objective (Eq. teacher-loss)

    L = λ_a L_act + λ_v L_vid + λ_c L_con + λ_w L_w + λ_e (L_evt + L_band) + L_ACC + λ_σ ||log σ||²

L_act / L_vid are velocity MSEs on the action / video frames (per-sample weights
``action_weight`` / ``has_rgb``); L_con is the heteroscedastic loss (Eq. contact-loss, with
the squared residual averaged over each group's values) on x̂0 = x_τ − τ v of the contact
frames; L_w the mean squared x̂0 error of the arm-wrench group; L_evt / L_band the event head
CE and the packed event-band MSE; L_ACC the gate BCE + event CE.  ``has_tactile = 0`` masks
every contact term (and the contact target frames are the zero package there).  ACC is
trained in two passes: a gradient-free sample of ``acc_inner_steps`` Euler steps whose ACC
input is ``noisy_package_summary(target)`` supplies the previous-package summary of the
second, trained pass (:meth:`HapticWAM.two_pass_summary`, which distillation uses too).

Inference (:meth:`HapticWAM.sample`): K candidates in one batched forward per Euler step, from
Gaussian noise at τ = 1 to τ = 0; the ACC key bias is computed once per replan (it depends on
observations and the previous package only).

Backbone directories are in the format of :mod:`hapticwam.models.backbone` (:func:`load_backbone`;
:func:`~hapticwam.models.backbone.save_backbone` writes one from modules, e.g. for tests).  Teacher /
student checkpoints store the whole model state dict with :meth:`HapticWAM.checkpoint_config` and
:meth:`HapticWAM.normalizers`; :func:`load_wam` rebuilds the model from one.
"""
from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, NamedTuple

import numpy as np
import torch
import torch.nn.functional as Fn
from torch import nn

from hapticwam.configs import ModelConfig
from hapticwam.data import schema
from hapticwam.data.tasks import checkpoint_tasks, get_task, model_tasks, task_index
from hapticwam.models import backbone as backbone_format
from hapticwam.models import layout as L
from hapticwam.models.acc import (ACC, ACCOutput, acc_loss, mean_abs_field_change, noisy_package_summary,
                                  package_summary)
from hapticwam.models.backbone import text_config
from hapticwam.models.contact_codec import (ACTION_REPRS, GROUPS, PACKAGE_KEYS, SUMMARY_DIM, CodecScales,
                                            ContactCodec, decode_action_rows, encode_action_rows, split_groups)
from hapticwam.models.dit import DiT, DiTConfig, dit_config
from hapticwam.models.flow import RectifiedFlow
from hapticwam.models.heads import (ContactHeads, band_loss, event_loss, heteroscedastic_contact_loss,
                                    uncertainty_reg)
from hapticwam.models.hht import HHTNorm, HapticTokenizer
from hapticwam.models.locator import FEATURE_DIM as LOCATOR_DIM
from hapticwam.models.locator import OFFSET_SCALE_M as LOCATOR_OFFSET_M
from hapticwam.models.locator import ObjectLocator
from hapticwam.models.lora import apply_lora, lora_parameters
from hapticwam.models.readout import ActionReadout, touch_inputs
from hapticwam.models.text import TextEncoder
from hapticwam.models.vae import CausalVideoVAE, VAEConfig

MECH_GRID = (36, 48)              # (H, W) the mechanics encoder E_X expects
GEL_SIZE = L.RGB_SIZE             # gel images are resized to the VAE's 64 x 64 input
N_GEN = L.N_VIDEO + L.N_CONTACT + L.N_ACTION   # generated frames (10)
TACTILE_KEYS = ("gel", "fields", "fields_prev", "contact_state")
PREV_ROWS = 16                    # rows of the previous executed chunk in every observation
# standardisation of the privileged object position (ModelConfig.privileged_object): the start
# region's centre and about its spread (sim.scene.START_CENTER, sim.tasks.START_JITTER)
PRIV_OBJ_MEAN = torch.tensor([0.30, -0.14, 0.03])
PRIV_OBJ_STD = torch.tensor([0.03, 0.03, 0.02])
LOSS_TERMS = ("l_act", "l_vid", "l_con", "l_w", "l_evt", "l_band", "l_acc", "l_sigma")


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


# --- batches ----------------------------------------------------------------------------------

def obs_to_batch(observations: list[dict], tasks=None) -> dict:
    """Env observation dicts -> a batch for :meth:`HapticWAM.sample`.

    Each dict needs ``rgb (H, W, 3)``, ``robot_state (16,)``, ``wrench_hist (k, 6)``,
    ``prev_chunk (16, 7)`` and ``task`` (name; its id is its position in ``tasks``, the model's
    ``HapticWAM.tasks``, default every registered task) or ``task_id``; the teacher keys ``gel``,
    ``fields``, ``fields_prev``, ``contact_state`` are kept when every dict has them.
    """
    if not observations:
        raise ValueError("obs_to_batch: empty list of observations")
    for i, o in enumerate(observations):
        missing = [k for k in ("rgb", "robot_state", "wrench_hist", "prev_chunk") if k not in o]
        if "task" not in o and "task_id" not in o:
            missing.append("task")
        if missing:
            raise ValueError(f"obs_to_batch: observation {i} lacks {missing} (the policy keeps "
                             f"prev_chunk, the last executed 16 x 7 chunk)")
    out = {k: np.stack([np.asarray(o[k]) for o in observations])
           for k in ("rgb", "robot_state", "wrench_hist", "prev_chunk")}
    tasks = model_tasks(tasks)
    out["task_id"] = np.asarray([o["task_id"] if "task_id" in o else task_index(tasks, o["task"], "HapticWAM")
                                 for o in observations], np.int64)
    for k in TACTILE_KEYS + ("object_pos", "rgb_start"):
        if all(k in o for o in observations):
            out[k] = np.stack([np.asarray(o[k]) for o in observations])
    return out


def _to_tensors(batch: Mapping, device) -> dict:
    out = {}
    for k, v in batch.items():
        if isinstance(v, torch.Tensor):
            out[k] = v.to(device)
        elif isinstance(v, np.ndarray) and v.dtype.kind in "biuf":
            out[k] = torch.from_numpy(np.ascontiguousarray(v)).to(device)
        else:
            out[k] = v
    return out


def _images(x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """uint8 ``(M, H, W, 3)`` -> float ``(M, 3, h, w)`` in [-1, 1] at ``size``."""
    y = x.float().permute(0, 3, 1, 2) / 127.5 - 1.0
    if tuple(y.shape[-2:]) != tuple(size):
        y = Fn.interpolate(y, size=size, mode="bilinear", align_corners=False, antialias=True)
    return y


def _randn(shape, generator: torch.Generator | None, device) -> torch.Tensor:
    gdev = generator.device if generator is not None else device
    return torch.randn(shape, generator=generator, device=gdev).to(device)


class ObsEncoding(NamedTuple):
    frames: torch.Tensor                 # (B, n_obs, 16, 8, 8) observation group in layout order
    wrench_vec: torch.Tensor             # (B, wrench_dim) pooled E_w
    tactile_change: torch.Tensor | None  # (B, 16) teacher only
    prev_chunk: torch.Tensor             # (B, 16, 7)
    text: torch.Tensor                   # (B, L, text_dim)
    film: torch.Tensor | None = None     # (B, 2 hht_width) state FiLM embedding (state_film)
    state: torch.Tensor | None = None    # (B, S) standardised state vector (FiLM's input; the readout's)

    def repeat(self, k: int) -> "ObsEncoding":
        """Each sample repeated ``k`` times (candidate-major within a sample): B -> B k."""
        return ObsEncoding(*(None if t is None else t.repeat_interleave(k, 0) for t in self))


@dataclass
class SampleOutput:
    actions: torch.Tensor          # (B, K, 16, 7) physical actions
    package: dict                  # codec.unpack per candidate, every entry (B, K, ...)
    event_probs: torch.Tensor      # (B, K, 3, 5) softmax of ψ_e
    log_sigma: torch.Tensor        # (B, K, 3, 7) ψ_σ per output group
    contact_frames: torch.Tensor   # (B, K, 3, 16, 8, 8) packed (pass one candidate's as prev_package)
    video: torch.Tensor            # (B, K, 3, 16, 8, 8) generated video latents
    gate: torch.Tensor             # (B,) ACC gate g
    p_evt: torch.Tensor            # (B, 5) ACC event distribution
    prev_package: torch.Tensor     # (B, 3, 16, 8, 8) the previous-package input ACC used
    readout_inputs: torch.Tensor | None = None   # (B, K, D) the action readout's standardised inputs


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
        x = _images(rgb.flatten(0, 1), L.RGB_SIZE).unflatten(0, (B, T))        # (B, 13, 3, 64, 64)
        return self.vae.encode(x)[0]

    @torch.no_grad()
    def encode_image(self, img: torch.Tensor) -> torch.Tensor:
        """uint8 ``(M, H, W, 3)`` -> ``(M, 16, 8, 8)`` (the first causal latent)."""
        return self.vae.encode_image(_images(img, L.RGB_SIZE))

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
            fields = _resize_fields(batch["fields"])                           # (B, 2, 8, 36, 48)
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
        first, _ = self.integrate(obs, acc1, _randn((B, N_GEN) + tuple(x0_contact.shape[2:]), generator, dev),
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
        tau_f = torch.cat([tg.new_zeros(B, self.n_obs), tg], 1)                # (B, F)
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
        """Teacher objective on a window batch -> ``(loss, metrics)`` (floats)."""
        cfg = self.cfg
        b = _to_tensors(batch, self.device)
        x0, rgb0 = self.targets(b)                                             # (B, 10, ...), (B, 16, 8, 8)
        B, dev = x0.shape[0], x0.device
        obs = self.encode_observation(b, rgb0=rgb0)
        has_t = b["has_tactile"].float().reshape(B)
        noise = _randn(x0.shape, generator, dev)
        tau = self.flow.sample_tau(B, generator=generator,
                                   device=generator.device if generator is not None else dev).to(dev)
        x_tau = self.flow.add_noise(x0, noise, tau)

        # ACC two-pass: a gradient-free sample (ACC fed a noisy target summary) gives c̄
        acc_out = self.run_acc(obs, self.two_pass_summary(obs, x0[:, self.sl_contact], generator))

        v, h_c = self.denoise(obs, x_tau, tau, acc_out)                        # (B, 10, ...), (B, 3, T, W)
        v_star = self.flow.target(x0, noise)
        sq = (v - v_star) ** 2
        w_act = b["action_weight"].float().reshape(B)
        w_vid = b["has_rgb"].float().reshape(B) if "has_rgb" in b else torch.ones(B, device=dev)
        l_act = _weighted_mean(self.action_loss(sq[:, self.sl_action]), w_act)
        l_vid = _weighted_mean(sq[:, self.sl_video].flatten(1).mean(1), w_vid)

        x0_hat_c = self.flow.x0_estimate(x_tau[:, self.sl_contact], tau, v[:, self.sl_contact])
        x0_c = x0[:, self.sl_contact]
        ev_logits, log_sigma = self.heads(h_c)                                 # (B, 3, 5), (B, 3, 7)
        l_con = heteroscedastic_contact_loss(x0_hat_c, x0_c, log_sigma, nu=cfg.nu, valid_mask=has_t,
                                             normalize=True)
        arm = GROUPS.index("arm_wrench")
        d_arm = ((split_groups(x0_hat_c)[arm] - split_groups(x0_c)[arm]) ** 2).mean(-1)   # (B, 3)
        l_w = _weighted_mean(d_arm.mean(1), has_t)
        event = b["c_event"].long()
        l_evt = event_loss(ev_logits, event, valid_mask=has_t)
        l_band = band_loss(x0_hat_c, event, valid_mask=has_t)
        l_sigma = uncertainty_reg(log_sigma, valid_mask=has_t)
        keep = has_t > 0
        if bool(keep.any()):                                                   # ACC labels need tactile
            l_acc = acc_loss(_acc_rows(acc_out, keep), b["c_contact"].float().reshape(B)[keep],
                             event[keep, 0], lambda_g=cfg.lambda_g, lambda_e=cfg.lambda_e)
        else:
            l_acc = x0.new_zeros(())
        loss = (cfg.lambda_a * l_act + cfg.lambda_v * l_vid + cfg.lambda_c * l_con + cfg.lambda_w * l_w
                + cfg.lambda_e * (l_evt + l_band) + l_acc + cfg.lambda_sigma * l_sigma)
        with torch.no_grad():
            evt_acc = _weighted_mean((ev_logits.argmax(-1) == event).float().mean(1), has_t)
        terms = dict(l_act=l_act, l_vid=l_vid, l_con=l_con, l_w=l_w, l_evt=l_evt, l_band=l_band,
                     l_acc=l_acc, l_sigma=l_sigma)
        metrics = {"loss": float(loss.detach())}
        metrics.update({k: float(t.detach()) for k, t in terms.items()})
        metrics.update(tau=float(tau.mean()), acc_gate=float(acc_out.gate.detach().mean()),
                       evt_acc=float(evt_acc), mu_abs=float(self.acc.mu.detach().abs().mean()))
        return loss, metrics

    # --- inference ------------------------------------------------------------------------
    @torch.no_grad()
    def sample(self, obs_batch: Mapping, n_candidates: int = 4, n_steps: int = 10,
               prev_package: torch.Tensor | None = None, zero_contact: bool = False,
               zero_acc: bool = False, generator: torch.Generator | None = None, backbone=None) -> SampleOutput:
        """K candidate chunks per observation, all in one batched forward per Euler step.

        ``prev_package (B, 3, 16, 8, 8)``: the package imagined at the previous replan (None at
        the first replan: self-generated by one quick sample of ``max(1, n_steps // 2)`` steps
        with a zero previous-package input).  ``zero_acc`` zeros only that ACC input;
        ``zero_contact`` clamps the generated contact frames to the zero package.  ``backbone``:
        see :meth:`denoise` (used for every DiT call of the sample).
        """
        b = _to_tensors(obs_batch, self.device)
        obs = self.encode_observation(b)
        B, K, dev = obs.frames.shape[0], n_candidates, obs.frames.device
        shape = (N_GEN, L.LATENT_C, L.LATENT_H, L.LATENT_W)
        zeros = torch.zeros(B, SUMMARY_DIM, device=dev)
        if zero_acc:
            summary = zeros
            prev = torch.zeros(B, L.N_CONTACT, *shape[1:], device=dev)
        else:
            if prev_package is None:
                quick, _ = self.integrate(obs, self.run_acc(obs, zeros), _randn((B,) + shape, generator, dev),
                                          max(1, n_steps // 2), zero_contact, backbone)
                prev = quick[:, self.sl_contact]
            else:
                prev = torch.as_tensor(prev_package, dtype=torch.float32, device=dev)
                if tuple(prev.shape) != (B, L.N_CONTACT) + shape[1:]:
                    raise ValueError(f"prev_package must be ({B}, {L.N_CONTACT}, 16, 8, 8), got {tuple(prev.shape)}")
            summary = package_summary(prev, self.codec)
        acc_out = self.run_acc(obs, summary)
        acc_k = _acc_rows(acc_out, torch.arange(B, device=dev).repeat_interleave(K))
        obs_k = obs.repeat(K)
        noise = _randn((B * K,) + shape, generator, dev)
        if self.readout is None:
            x, h_c = self.integrate(obs_k, acc_k, noise, n_steps, zero_contact, backbone)
        else:
            x, h_c, pooled = self.integrate(obs_k, acc_k, noise, n_steps, zero_contact, backbone, first_pooled=True)
        ev_logits, log_sigma = self.heads(h_c)                                 # (BK, 3, 5), (BK, 3, 7)
        contact = x[:, self.sl_contact]
        split = lambda t: t.unflatten(0, (B, K))                               # noqa: E731
        package = {k: split(v) for k, v in self.codec.unpack(contact).items()}
        prev_rows = obs.prev_chunk.float().repeat_interleave(K, 0)             # (BK, 16, 7)
        readout_inputs = None
        if self.readout is None:
            actions = decode_action_rows(self.codec.unpack_actions(x[:, self.sl_action]), prev_rows, self.action_repr)
        else:                                  # the action readout (models.readout) on each candidate
            ro = self.readout
            touch = None
            if ro.touch_dim:                   # the summary ACC read; a teacher's measured contact state
                touch = touch_inputs(summary, None if self.student else b["contact_state"]).repeat_interleave(K, 0)
            z = ro.standardised(ro.raw_features(obs_k.state, b["task_id"].reshape(B).repeat_interleave(K), pooled,
                                                acc_k.gate, acc_k.p_evt, touch))
            actions = decode_action_rows(ro.rows(z), prev_rows, "target")
            readout_inputs = split(z)
        return SampleOutput(actions=split(actions), package=package,
                            event_probs=split(ev_logits.softmax(-1)), log_sigma=split(log_sigma),
                            contact_frames=split(contact), video=split(x[:, self.sl_video]),
                            gate=acc_out.gate, p_evt=acc_out.p_evt, prev_package=prev, readout_inputs=readout_inputs)


def _acc_rows(out: ACCOutput, rows: torch.Tensor) -> ACCOutput:
    """The per-sample fields of ``out`` indexed by ``rows`` (bool mask or indices); μ is shared."""
    return out._replace(**{k: getattr(out, k)[rows] for k in out._fields
                           if k != "key_bias_scale" and getattr(out, k) is not None})


def _weighted_mean(per_sample: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Σ w_b x_b / max(Σ w_b, 1); samples with w = 0 contribute neither value nor gradient."""
    x = torch.where(w > 0, per_sample, torch.zeros_like(per_sample))
    return (x * w).sum() / w.sum().clamp(min=1.0)


def _resize_fields(fields: torch.Tensor) -> torch.Tensor:
    """``(B, 2, 8, H, W)`` -> ``(B, 2, 8, 36, 48)`` (area when shrinking, bilinear otherwise), NaN -> 0."""
    x = torch.nan_to_num(fields.float())
    if tuple(x.shape[-2:]) == MECH_GRID:
        return x
    B, nf, C = x.shape[:3]
    y = x.flatten(0, 1)
    if x.shape[-2] >= MECH_GRID[0] and x.shape[-1] >= MECH_GRID[1]:
        y = Fn.interpolate(y, size=MECH_GRID, mode="area")
    else:
        y = Fn.interpolate(y, size=MECH_GRID, mode="bilinear", align_corners=False)
    return y.reshape(B, nf, C, *MECH_GRID)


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
    model = HapticWAM(_dataclass_from_dict(ModelConfig, config["model"]), student=bool(config["student"]),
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
