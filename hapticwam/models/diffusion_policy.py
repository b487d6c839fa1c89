"""Diffusion Policy baseline (Chi et al. 2023; paper, Baselines): a visuomotor DDPM over 16 x 7 action chunks.

    policy = DiffusionPolicy(dp_config("tiny"), normalizer=DPNormalizer.fit(actions, states, wrenches))
    loss, metrics = policy(batch)                      # training (Trainer contract)
    chunk = policy.predict_action_chunk(obs_batch)     # (B, 16, 7) physical units, DDIM sampling
    policy.reset(seed=0); a = policy.select_action(env_obs)   # (7,) per 10 Hz step, replans every 8

It conditions on the last two scene frames, robot state, the arm-wrench history and the task;
the networks are :mod:`~hapticwam.models.dp_nets`'s, the rest follows ``real-stanford/diffusion_policy``.
"""
from __future__ import annotations

import dataclasses
import math
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

import numpy as np
import torch
from torch import nn

from hapticwam.data import schema
from hapticwam.data.tasks import checkpoint_tasks, model_tasks, task_index
from hapticwam.models.dp_nets import ConditionalUnet1D, ImageEncoder, image_to_unit, random_shift

KIND = "dp"
BETA_SCHEDULES = ("squaredcos_cap_v2", "linear")
POOLS = ("spatial_softmax", "avg")
RANGE_EPS = 1e-4          # diffusion_policy's LinearNormalizer: dims with a smaller range are not scaled
NORM_FIELDS = {"action": schema.ACTION_DIM, "robot_state": schema.ROBOT_STATE_DIM, "wrench": schema.WRENCH_DIM}


# --- configuration -------------------------------------------------------------------------
@dataclass(frozen=True)
class DPConfig:
    """Diffusion Policy sizes, horizons, noise schedule and deployment history.

    Defaults follow Chi et al.'s ``config/train_diffusion_unet_real_image_workspace.yaml``
    (horizons, DDIM over 100 squaredcos_cap_v2 steps with clipping and final alpha 1, epsilon
    prediction, kernel 5, 8 groups); its U-Net widths are ``DP_SIZES["paper"]``."""
    # horizons (Chi et al.: To = 2, Tp = 16, Ta = 8)
    obs_horizon: int = 2
    obs_spacing_s: float = 0.1            # training: seconds between history frames
    # deployment (select_action); None = obs_spacing_s.  The paper's real-robot DP ran with frames
    # 0.486 s apart (its replan latency): set this to reproduce that mismatch
    history_spacing_s: float | None = None
    horizon: int = 16                     # predicted chunk rows (10 Hz actions)
    n_action_steps: int = 8               # rows executed per chunk before replanning
    control_dt: float = 1.0 / schema.RATES["action"]   # select_action clock when obs has no "t"
    # inputs
    action_dim: int = schema.ACTION_DIM
    state_dim: int = schema.ROBOT_STATE_DIM
    wrench_history: int = 32
    image_size: tuple[int, int] = (64, 64)
    n_tasks: int = len(schema.TASKS)
    # image encoder
    enc_channels: tuple[int, ...] = (16, 32, 64)
    enc_blocks: int = 1                   # BasicBlocks per stage
    pool: str = "spatial_softmax"
    n_keypoints: int = 16
    image_feature_dim: int = 32           # per frame
    shift_pad: int = 4                    # training augmentation: random shift by up to this many pixels
    # low-dimensional encoder and task embedding
    lowdim_hidden: int = 64
    lowdim_feature_dim: int = 32
    task_embed_dim: int = 8               # 0: no task conditioning
    # noise model
    down_dims: tuple[int, ...] = (32, 64, 128)
    kernel_size: int = 5
    n_groups: int = 8
    step_embed_dim: int = 32
    # diffusion
    num_train_timesteps: int = 100
    beta_schedule: str = "squaredcos_cap_v2"
    beta_start: float = 1e-4              # "linear" only
    beta_end: float = 0.02
    clip_sample: bool = True
    clip_sample_range: float = 1.0
    num_inference_steps: int = 10

    def __post_init__(self):
        def bad(msg):
            raise ValueError(f"DPConfig.{msg}")
        for name in ("obs_horizon", "horizon", "n_action_steps", "action_dim", "state_dim", "wrench_history",
                     "n_tasks", "enc_blocks", "n_keypoints", "image_feature_dim", "lowdim_hidden",
                     "lowdim_feature_dim", "kernel_size", "n_groups", "step_embed_dim", "num_train_timesteps",
                     "num_inference_steps"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                bad(f"{name} must be an integer >= 1, got {v!r}")
        if self.n_action_steps > self.horizon:
            bad(f"n_action_steps ({self.n_action_steps}) must be <= horizon ({self.horizon})")
        if self.obs_spacing_s <= 0 or self.control_dt <= 0:
            bad(f"obs_spacing_s and control_dt must be > 0, got {self.obs_spacing_s}, {self.control_dt}")
        if self.history_spacing_s is not None and self.history_spacing_s <= 0:
            bad(f"history_spacing_s must be > 0 or None, got {self.history_spacing_s}")
        if len(self.image_size) != 2 or min(self.image_size) < 8:
            bad(f"image_size must be (H, W) with both >= 8, got {self.image_size}")
        if not self.enc_channels or min(self.enc_channels) < 1:
            bad(f"enc_channels must be a non-empty tuple of positive widths, got {self.enc_channels}")
        if self.pool not in POOLS:
            bad(f"pool must be one of {POOLS}, got {self.pool!r}")
        if not 0 <= self.shift_pad < min(self.image_size) // 2:
            bad(f"shift_pad must be in [0, {min(self.image_size) // 2}), got {self.shift_pad}")
        if self.task_embed_dim < 0:
            bad(f"task_embed_dim must be >= 0, got {self.task_embed_dim}")
        if not self.down_dims or min(self.down_dims) < 1:
            bad(f"down_dims must be a non-empty tuple of positive widths, got {self.down_dims}")
        if any(d % self.n_groups for d in self.down_dims):
            bad(f"every down_dims entry must be divisible by n_groups={self.n_groups}, got {self.down_dims}")
        if self.horizon % (2 ** (len(self.down_dims) - 1)):
            bad(f"horizon ({self.horizon}) must be divisible by 2**(len(down_dims) - 1) = "
                f"{2 ** (len(self.down_dims) - 1)} (the U-Net halves it per level)")
        if self.kernel_size % 2 == 0:
            bad(f"kernel_size must be odd, got {self.kernel_size}")
        if self.step_embed_dim % 2 or self.step_embed_dim < 4:
            bad(f"step_embed_dim must be even and >= 4, got {self.step_embed_dim}")
        if self.beta_schedule not in BETA_SCHEDULES:
            bad(f"beta_schedule must be one of {BETA_SCHEDULES}, got {self.beta_schedule!r}")
        if self.num_inference_steps > self.num_train_timesteps:
            bad(f"num_inference_steps ({self.num_inference_steps}) must be <= num_train_timesteps "
                f"({self.num_train_timesteps})")
        if self.clip_sample_range <= 0:
            bad(f"clip_sample_range must be > 0, got {self.clip_sample_range}")

    @property
    def deploy_spacing_s(self) -> float:
        return self.obs_spacing_s if self.history_spacing_s is None else self.history_spacing_s

    @property
    def cond_dim(self) -> int:
        """Observation features fed to every FiLM layer (the U-Net adds the step embedding)."""
        return self.obs_horizon * self.image_feature_dim + self.lowdim_feature_dim + self.task_embed_dim


DP_SIZES: dict[str, DPConfig] = {
    "tiny": DPConfig(),                                                        # CPU / CI
    # Chi et al.'s real-robot U-Net; a ResNet18-width encoder (2 BasicBlocks per stage)
    "paper": DPConfig(enc_channels=(64, 128, 256, 512), enc_blocks=2, n_keypoints=32, image_feature_dim=64,
                      lowdim_hidden=256, lowdim_feature_dim=64, task_embed_dim=16,
                      down_dims=(512, 1024, 2048), step_embed_dim=128),
}


def dp_config(size: str = "tiny", **overrides) -> DPConfig:
    if size not in DP_SIZES:
        raise ValueError(f"unknown Diffusion Policy size {size!r}; expected one of {sorted(DP_SIZES)}")
    return dataclasses.replace(DP_SIZES[size], **overrides)


def dp_config_from_dict(d: Mapping) -> DPConfig:
    """Inverse of ``dataclasses.asdict`` after a JSON round trip (lists back to tuples)."""
    names = {f.name for f in dataclasses.fields(DPConfig)}
    unknown = sorted(set(d) - names)
    if unknown:
        raise ValueError(f"DPConfig: unknown keys {unknown} in the checkpoint config")
    return DPConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


# --- normalisation -------------------------------------------------------------------------
class DPNormalizer(nn.Module):
    """Per-dimension min-max to [-1, 1] of actions, robot state and wrench (diffusion_policy's rule).

    ``y = x * scale + offset`` maps [min, max] onto [-1, 1].  A dimension whose range is below
    :data:`RANGE_EPS` (e.g. a rotation delta the demonstrations never use) is mapped to 0 and
    back to its constant (diffusion_policy only centres it, so a sampled value in [-1, 1] would
    come back as min +- 1).  The statistics are float32 buffers (they travel in the weights)
    and :meth:`to_dict` (``normalizers.json``) holds the same float32 min / max, so
    ``from_dict(to_dict())`` is exact.  Images use the fixed map uint8 -> [-1, 1].
    """

    def __init__(self, stats: Mapping[str, Mapping[str, list]] | None = None):
        super().__init__()
        for name, dim in NORM_FIELDS.items():
            lo = np.full(dim, -1.0) if stats is None else np.asarray(stats[name]["min"], np.float64)
            hi = np.full(dim, 1.0) if stats is None else np.asarray(stats[name]["max"], np.float64)
            if lo.shape != (dim,) or hi.shape != (dim,):
                raise ValueError(f"DPNormalizer: {name} min/max must have shape ({dim},), got {lo.shape}, {hi.shape}")
            if not (np.isfinite(lo).all() and np.isfinite(hi).all()) or (hi < lo).any():
                raise ValueError(f"DPNormalizer: {name} min/max must be finite with max >= min")
            lo, hi = lo.astype(np.float32).astype(np.float64), hi.astype(np.float32).astype(np.float64)
            flat = (hi - lo) < RANGE_EPS
            rng = np.where(flat, 1.0, hi - lo)
            scale = np.where(flat, 0.0, 2.0 / rng)
            offset = np.where(flat, 0.0, -1.0 - 2.0 * lo / rng)
            inv_scale = np.where(flat, 0.0, rng / 2.0)
            inv_offset = np.where(flat, (lo + hi) / 2.0, lo + rng / 2.0)
            for key, v in (("min", lo), ("max", hi), ("scale", scale), ("offset", offset),
                           ("inv_scale", inv_scale), ("inv_offset", inv_offset)):
                self.register_buffer(f"{name}_{key}", torch.tensor(v, dtype=torch.float32))

    @classmethod
    def fit(cls, actions: np.ndarray, robot_state: np.ndarray, wrench: np.ndarray) -> "DPNormalizer":
        """From training arrays ``(..., 7)``, ``(..., 16)``, ``(..., 6)`` (any leading shape)."""
        stats = {}
        for name, arr in (("action", actions), ("robot_state", robot_state), ("wrench", wrench)):
            a = np.asarray(arr, np.float64).reshape(-1, NORM_FIELDS[name])
            if a.shape[0] == 0:
                raise ValueError(f"DPNormalizer.fit: no {name} samples")
            stats[name] = {"min": a.min(0).tolist(), "max": a.max(0).tolist()}
        return cls(stats)

    def to_dict(self) -> dict:
        return {name: {"min": getattr(self, f"{name}_min").tolist(), "max": getattr(self, f"{name}_max").tolist()}
                for name in NORM_FIELDS}

    @classmethod
    def from_dict(cls, d: Mapping) -> "DPNormalizer":
        return cls(d)

    def normalize(self, name: str, x: torch.Tensor) -> torch.Tensor:
        return x * getattr(self, f"{name}_scale") + getattr(self, f"{name}_offset")

    def unnormalize(self, name: str, y: torch.Tensor) -> torch.Tensor:
        return y * getattr(self, f"{name}_inv_scale") + getattr(self, f"{name}_inv_offset")


# --- noise schedule (stateless) ------------------------------------------------------------
class DDPMSchedule:
    """DDPM forward process and DDIM (eta = 0) reverse steps, as diffusers' DDPM/DDIMScheduler.

    squaredcos_cap_v2: ``beta_i = min(1 - abar((i+1)/T) / abar(i/T), 0.999)`` with
    ``abar(s) = cos((s + 0.008) / 1.008 * pi / 2)^2`` (Nichol & Dhariwal).
    """

    def __init__(self, cfg: DPConfig):
        T = cfg.num_train_timesteps
        if cfg.beta_schedule == "squaredcos_cap_v2":
            abar = lambda s: math.cos((s + 0.008) / 1.008 * math.pi / 2) ** 2   # noqa: E731
            betas = np.array([min(1 - abar((i + 1) / T) / abar(i / T), 0.999) for i in range(T)])
        else:
            betas = np.linspace(cfg.beta_start, cfg.beta_end, T)
        self.T = T
        self.betas = torch.tensor(betas, dtype=torch.float32)
        self.alphas_cumprod = torch.tensor(np.cumprod(1.0 - betas), dtype=torch.float32)   # (T,)
        self.clip = cfg.clip_sample_range if cfg.clip_sample else None

    def add_noise(self, x0: torch.Tensor, eps: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """x_t = sqrt(abar_t) x0 + sqrt(1 - abar_t) eps; ``x0``/``eps`` (B, ...), ``t`` (B,) long."""
        ab = self.alphas_cumprod.to(x0.device)[t].view(-1, *([1] * (x0.dim() - 1)))
        return ab.sqrt() * x0 + (1 - ab).sqrt() * eps

    def ddim_timesteps(self, n: int) -> list[int]:
        """``n`` descending steps with diffusers' "leading" spacing (T=100, n=10: 90, 80, ..., 0)."""
        if not 1 <= n <= self.T:
            raise ValueError(f"DDIM needs 1 <= n_steps <= {self.T}, got {n}")
        ratio = self.T // n
        return [i * ratio for i in reversed(range(n))]

    def ddim_step(self, eps: torch.Tensor, t: int, prev_t: int, x: torch.Tensor) -> torch.Tensor:
        """One deterministic DDIM step x_t -> x_{prev_t} (``prev_t < 0``: alpha_prev = 1)."""
        ab = float(self.alphas_cumprod[t])
        ab_prev = float(self.alphas_cumprod[prev_t]) if prev_t >= 0 else 1.0
        x0 = (x - math.sqrt(1 - ab) * eps) / math.sqrt(ab)
        if self.clip is not None:
            x0 = x0.clamp(-self.clip, self.clip)
        return math.sqrt(ab_prev) * x0 + math.sqrt(1 - ab_prev) * eps


# --- the policy ----------------------------------------------------------------------------
def _as_tensor(x, dtype=None) -> torch.Tensor:
    t = x if isinstance(x, torch.Tensor) else torch.as_tensor(np.asarray(x))
    return t if dtype is None else t.to(dtype)


class DiffusionPolicy(nn.Module):
    """Image + state + wrench conditioned DDPM over 16 x 7 action chunks, with LeRobot's policy
    contract (``forward``, ``predict_action_chunk``, ``select_action`` with queues, ``reset``).

    Differences from Chi et al., all forced by this project's data: 64 x 64 images (a small
    ResNet, a random shift instead of a random crop), the chunk starts at the current step (the
    windows' actions are issued at anchor + 0.0 .. 1.5 s, so execution starts at row 0, not
    ``n_obs_steps - 1``), and the wrench history and a task embedding as extra conditioning (one
    policy for every task; Chi et al. train one per task).  ``tasks``: the task names of the
    task embedding, in order (``task_id`` is a position in it; default every registered task;
    the checkpoint stores them); ``cfg.n_tasks`` follows them."""

    def __init__(self, cfg: DPConfig | None = None, normalizer: DPNormalizer | None = None, tasks=None):
        super().__init__()
        self.tasks = model_tasks(tasks)
        cfg = cfg or DPConfig()
        self.cfg = cfg = cfg if cfg.n_tasks == len(self.tasks) else dataclasses.replace(cfg, n_tasks=len(self.tasks))
        self.normalizer = normalizer if normalizer is not None else DPNormalizer()
        self.image_encoder = ImageEncoder(cfg)
        low_in = cfg.obs_horizon * cfg.state_dim + cfg.wrench_history * schema.WRENCH_DIM
        self.lowdim_encoder = nn.Sequential(nn.Linear(low_in, cfg.lowdim_hidden), nn.Mish(),
                                            nn.Linear(cfg.lowdim_hidden, cfg.lowdim_feature_dim))
        self.task_embed = nn.Embedding(cfg.n_tasks, cfg.task_embed_dim) if cfg.task_embed_dim else None
        self.unet = ConditionalUnet1D(cfg.action_dim, cfg.cond_dim, cfg.down_dims, cfg.kernel_size,
                                      cfg.n_groups, cfg.step_embed_dim)
        self.schedule = DDPMSchedule(cfg)
        self.reset()

    # --- bookkeeping ----------------------------------------------------------------------
    @property
    def device(self) -> torch.device:
        return self.normalizer.action_scale.device

    def param_groups(self, lr: float = 1e-4, weight_decay: float = 1e-6) -> list[dict]:
        """One AdamW group with Chi et al.'s betas (0.95, 0.999) and weight decay."""
        return [{"params": [p for p in self.parameters() if p.requires_grad], "lr": lr,
                 "weight_decay": weight_decay, "betas": (0.95, 0.999), "name": "dp"}]

    def report_params(self) -> tuple[int, int]:
        """(trainable, total) parameter counts."""
        return (sum(p.numel() for p in self.parameters() if p.requires_grad),
                sum(p.numel() for p in self.parameters()))

    def checkpoint_config(self) -> dict:
        return {"dp": dataclasses.asdict(self.cfg), "tasks": list(self.tasks)}

    def normalizers(self) -> dict:
        return self.normalizer.to_dict()

    @classmethod
    def from_checkpoint(cls, state_dict: Mapping[str, torch.Tensor], config: Mapping,
                        normalizers: Mapping) -> "DiffusionPolicy":
        """Rebuild from ``load_checkpoint`` contents (``config["dp"]`` and the normalizers)."""
        if "dp" not in config:
            raise ValueError(f"DiffusionPolicy.from_checkpoint: config has no 'dp' section (keys {sorted(config)})")
        policy = cls(dp_config_from_dict(config["dp"]), DPNormalizer.from_dict(normalizers), checkpoint_tasks(config))
        policy.load_state_dict(dict(state_dict), strict=True)
        return policy

    # --- observations ---------------------------------------------------------------------
    def _obs_tensors(self, batch: Mapping) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """(rgb (B, To, H, W, 3) uint8, state (B, To, 16), wrench (B, K, 6), task (B,)) from a batch.

        With ``obs_rgb`` / ``obs_state`` (the earlier frames :mod:`hapticwam.train.dp` adds at
        ``anchor - k * obs_spacing_s``) the history is used as given; otherwise a window batch's
        current frame ``rgb[:, 0]`` (or an image batch ``rgb`` (B, H, W, 3)) and ``robot_state``
        are repeated To times, as Chi et al. / LeRobot pad the first step of an episode.
        """
        To, dev = self.cfg.obs_horizon, self.device
        if "obs_rgb" in batch:
            rgb, state = _as_tensor(batch["obs_rgb"]), _as_tensor(batch["obs_state"], torch.float32)
        else:
            rgb = _as_tensor(batch["rgb"])
            rgb = rgb[:, 0] if rgb.dim() == 5 else rgb               # (B, H, W, 3)
            rgb = rgb[:, None].expand(-1, To, -1, -1, -1)
            state = _as_tensor(batch["robot_state"], torch.float32)[:, None].expand(-1, To, -1)
        if rgb.dim() != 5 or rgb.shape[1] != To or tuple(rgb.shape[2:4]) != tuple(self.cfg.image_size):
            raise ValueError(f"DiffusionPolicy: images must be (B, {To}, {self.cfg.image_size[0]}, "
                             f"{self.cfg.image_size[1]}, 3), got {tuple(rgb.shape)}")
        wrench = _as_tensor(batch["wrench_hist"], torch.float32)
        if wrench.shape[1:] != (self.cfg.wrench_history, schema.WRENCH_DIM):
            raise ValueError(f"DiffusionPolicy: wrench_hist must be (B, {self.cfg.wrench_history}, 6), "
                             f"got {tuple(wrench.shape)}")
        task = batch.get("task_id")
        task = torch.zeros(rgb.shape[0], dtype=torch.long) if task is None else _as_tensor(task, torch.long)
        return rgb.to(dev), state.to(dev), wrench.to(dev), task.reshape(-1).to(dev)

    def encode_obs(self, batch: Mapping, augment: bool = False,
                   generator: torch.Generator | None = None) -> torch.Tensor:
        """Observation batch -> global conditioning (B, cond_dim)."""
        rgb, state, wrench, task = self._obs_tensors(batch)
        B, To = rgb.shape[:2]
        img = image_to_unit(rgb)                                  # (B, To, 3, H, W)
        if augment and self.cfg.shift_pad:                        # one shift per sample, all its frames
            img = random_shift(img.flatten(1, 2), self.cfg.shift_pad, generator).view_as(img)
        f_img = self.image_encoder(img.flatten(0, 1)).view(B, -1)  # (B, To * F_img)
        low = torch.cat([self.normalizer.normalize("robot_state", state).flatten(1),
                         self.normalizer.normalize("wrench", wrench).flatten(1)], -1)
        feats = [f_img, self.lowdim_encoder(low)]                  # (B, F_low)
        if self.task_embed is not None:
            feats.append(self.task_embed(task))                    # (B, E)
        return torch.cat(feats, -1)

    # --- training -------------------------------------------------------------------------
    def forward(self, batch: Mapping, generator: torch.Generator | None = None) -> tuple[torch.Tensor, dict]:
        """DDPM epsilon-prediction loss on ``batch["actions"]`` (B, 16, 7); returns (loss, metrics).

        Per-sample MSE weighted by ``action_weight`` (failures / failed rollouts weigh 0).  A
        ``generator`` fixes noise, timesteps and augmentation (validation); augmentation only in
        training mode.
        """
        cond = self.encode_obs(batch, augment=self.training, generator=generator)
        x0 = self.normalizer.normalize("action", _as_tensor(batch["actions"], torch.float32).to(self.device))
        if x0.shape[1:] != (self.cfg.horizon, self.cfg.action_dim):
            raise ValueError(f"DiffusionPolicy: actions must be (B, {self.cfg.horizon}, {self.cfg.action_dim}), "
                             f"got {tuple(x0.shape)}")
        B = x0.shape[0]
        eps = torch.randn(x0.shape, generator=generator).to(self.device)
        t = torch.randint(0, self.schedule.T, (B,), generator=generator).to(self.device)
        pred = self.unet(self.schedule.add_noise(x0, eps, t), t, cond)   # (B, 16, 7)
        per = (pred - eps).pow(2).mean((1, 2))                            # (B,)
        w = batch.get("action_weight")
        w = torch.ones(B, device=self.device) if w is None else _as_tensor(w, torch.float32).to(self.device)
        loss = (per * w).sum() / w.sum().clamp_min(1e-8)
        return loss, {"l_eps": loss.detach(), "action_weight": w.mean().detach()}

    # --- inference ------------------------------------------------------------------------
    @torch.no_grad()
    def predict_action_chunk(self, batch: Mapping, generator: torch.Generator | None = None,
                             noise: torch.Tensor | None = None, n_steps: int | None = None) -> torch.Tensor:
        """DDIM-sample a chunk for each observation: (B, horizon, 7) in physical units.

        ``noise`` (B, horizon, 7) replaces the initial Gaussian draw; same noise / generator seed
        and weights -> the same chunk.
        """
        cond = self.encode_obs(batch, augment=False)
        B = cond.shape[0]
        shape = (B, self.cfg.horizon, self.cfg.action_dim)
        x = (torch.randn(shape, generator=generator) if noise is None else _as_tensor(noise, torch.float32))
        x = x.to(self.device)
        if tuple(x.shape) != shape:
            raise ValueError(f"predict_action_chunk: noise must be {shape}, got {tuple(x.shape)}")
        steps = self.schedule.ddim_timesteps(n_steps or self.cfg.num_inference_steps)
        for i, t in enumerate(steps):
            prev = steps[i + 1] if i + 1 < len(steps) else -1
            eps = self.unet(x, torch.full((B,), t, dtype=torch.long, device=self.device), cond)
            x = self.schedule.ddim_step(eps, t, prev, x)
        return self.normalizer.unnormalize("action", x)

    def reset(self, seed: int | None = None) -> None:
        """Clear the observation history and the action queue (call on ``env.reset``).

        ``seed`` makes the sampling noise of the following :meth:`select_action` calls reproducible.
        """
        self._history: deque = deque()          # (t, rgb (H, W, 3) uint8, state (16,)) oldest first
        self._actions: deque = deque()          # (7,) float32 rows still to execute
        self._clock = 0.0
        self._generator = None if seed is None else torch.Generator().manual_seed(int(seed))
        self.n_replans = 0

    def _history_obs(self, now: float) -> tuple[np.ndarray, np.ndarray]:
        """(To, H, W, 3), (To, 16): entries nearest before now - k * spacing, oldest first (pads with the oldest)."""
        sp, out = self.cfg.deploy_spacing_s, []
        for k in reversed(range(self.cfg.obs_horizon)):
            target = now - k * sp + 1e-6
            pick = self._history[0]
            for entry in self._history:
                if entry[0] <= target:
                    pick = entry
            out.append(pick)
        return np.stack([e[1] for e in out]), np.stack([e[2] for e in out])

    @torch.no_grad()
    def select_action(self, obs: Mapping) -> np.ndarray:
        """One action (7,) float32 for an environment observation (unbatched numpy, as ``HapticEnv``).

        Keys: ``rgb`` (H, W, 3) uint8, ``robot_state`` (16,), ``wrench_hist`` (32, 6), optional ``t``
        (s; else a ``control_dt`` clock) and ``task`` (name) or ``task_id``.  Every call records the
        observation; when the queue is empty a chunk is sampled from the history at the deployment
        spacing and its first ``n_action_steps`` rows are queued.
        """
        now = float(obs["t"]) if obs.get("t") is not None else self._clock
        self._clock = now + self.cfg.control_dt
        self._history.append((now, np.asarray(obs["rgb"], np.uint8), np.asarray(obs["robot_state"], np.float32)))
        keep = (self.cfg.obs_horizon - 1) * self.cfg.deploy_spacing_s + self.cfg.control_dt + 1e-6
        while len(self._history) > 1 and self._history[1][0] <= now - keep:
            self._history.popleft()
        if not self._actions:
            rgb, state = self._history_obs(now)
            if "task_id" in obs:
                task = int(obs["task_id"])
            else:
                task = task_index(self.tasks, obs["task"], "DiffusionPolicy") if obs.get("task") is not None else 0
            batch = {"obs_rgb": torch.from_numpy(rgb)[None], "obs_state": torch.from_numpy(state)[None],
                     "wrench_hist": torch.as_tensor(np.asarray(obs["wrench_hist"], np.float32))[None],
                     "task_id": torch.tensor([task])}
            chunk = self.predict_action_chunk(batch, generator=self._generator)[0].cpu().numpy()
            self._actions.extend(chunk[: self.cfg.n_action_steps].astype(np.float32))
            self.n_replans += 1
        return self._actions.popleft()


def load_dp(ckpt_dir: str | Path) -> DiffusionPolicy:
    """A ``"dp"`` checkpoint directory -> the deployed (EMA) policy in eval mode."""
    from hapticwam.checkpoint import load_checkpoint
    state, config, normalizers, _ = load_checkpoint(ckpt_dir, expected_kind=KIND)
    return DiffusionPolicy.from_checkpoint(state, config, normalizers).eval()
