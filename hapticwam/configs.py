"""Typed configs for every component and the named profiles ``ci``, ``quick``, ``paper``.

One code path: a profile only changes sizes and counts.  ``get_profile(name)`` returns a
fresh :class:`ExperimentConfig`; ``ExperimentConfig.replace(section, **kw)`` derives a
variant without mutating the original.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from hapticwam.data import schema

LOCATOR_FRAMES = ("current", "start")    # ModelConfig.locator_frame / BCConfig.locator_frame


def _check(cond: bool, msg: str) -> None:
    if not cond:
        raise ValueError(msg)


@dataclass(frozen=True)
class SimConfig:
    """Simulated rig: rates, sensor resolution, noise, safety guard."""
    tactile_grid: tuple[int, int] = (48, 36)   # (W, H) taxels per fingertip
    rgb_size: tuple[int, int] = (64, 64)       # (H, W) of the static scene camera
    render: bool = True                        # render RGB + gel images (False: physics/tactile only)
    episode_seconds: float = 14.0              # hard cap on an episode
    wrench_noise_std: float = 0.02             # relative noise on the "motor current" effort signal
    wrench_filter_hz: float = 8.0              # first-order low-pass cutoff of the wrench estimate
    guard_force_n: float = 60.0                # tactile safety guard: pinch force cutoff
    guard_action: str = "open"                 # "open" the gripper or "halt" the arm when tripped
    gripper_force_limit_n: float = 80.0        # actuator force range of the gripper
    tactile_noise_std: float = 0.03            # relative noise of the per-taxel (uncalibrated) force field
    tactile_bias: float = 0.05                 # multiplicative gain error of the per-taxel force field

    def __post_init__(self):
        _check(tuple(self.tactile_grid) in [tuple(g) for g in schema.TACTILE_GRIDS.values()]
               or (self.tactile_grid[0] >= 4 and self.tactile_grid[1] >= 3),
               f"SimConfig.tactile_grid must be (W, H) with W >= 4, H >= 3, got {self.tactile_grid}")
        _check(self.rgb_size[0] % 8 == 0 and self.rgb_size[1] % 8 == 0,
               f"SimConfig.rgb_size must be multiples of 8 (VAE downsampling), got {self.rgb_size}")
        _check(self.guard_action in ("open", "halt"),
               f"SimConfig.guard_action must be 'open' or 'halt', got {self.guard_action!r}")
        _check(self.episode_seconds > 1.0, f"SimConfig.episode_seconds must be > 1, got {self.episode_seconds}")


@dataclass(frozen=True)
class CollectConfig:
    """Demonstration counts per task and the validation split."""
    nominal: int = 250
    failures: int = 35
    seed: int = 0                 # base seed; episode i of a task uses seed + i
    workers: int = 1
    val_fraction: float = 0.11    # of nominal episodes (paper: 94 of 855 episodes)

    def __post_init__(self):
        _check(self.nominal >= 0 and self.failures >= 0, "CollectConfig counts must be >= 0")
        _check(0.0 <= self.val_fraction < 1.0, f"CollectConfig.val_fraction must be in [0, 1), got {self.val_fraction}")


@dataclass(frozen=True)
class WindowConfig:
    """Training-window timing (paper, Training and Inference) and event thresholds."""
    n_future_frames: int = 12          # future RGB targets
    frame_hz: float = 4.0              # 12 frames at 4 Hz = 3 s
    contact_offsets: tuple[float, ...] = (1.0, 2.0, 3.0)   # contact targets after the anchor (s)
    n_actions: int = 16                # action targets at 0.1 .. 1.6 s
    action_hz: float = 10.0
    wrench_history: int = 32           # last k controller ticks (0.256 s at 125 Hz)
    contact_force_n: float = 0.5       # resultant normal force above which a finger is in contact
    slip_threshold: float = 0.3        # slip score above which a held contact is "slip"
    windows_per_episode: int = 8       # paper: eight windows per episode
    # anchors lie in [0, duration - anchor_tail_s]; None: duration - horizon (3 s), which leaves
    # the last 3 s of every demonstration (lowering, release, retreat) without a single anchor.
    # Targets past the end are padded (last frame / tactile tick, zero deltas, last aperture).
    anchor_tail_s: float | None = None
    # of the windows_per_episode anchors, this many lie in the first start_span_s seconds (the
    # rest over the whole span as before): the first chunks, the only windows where the arm's
    # pose and previous chunk do not already tell where the object is (beyond the paper; 0: off)
    start_windows: int = 0
    start_span_s: float = 1.5

    def __post_init__(self):
        _check(0 <= self.start_windows <= self.windows_per_episode,
               f"WindowConfig.start_windows must be in 0..windows_per_episode ({self.windows_per_episode}), "
               f"got {self.start_windows}")
        _check(self.start_span_s > 0, f"WindowConfig.start_span_s must be > 0, got {self.start_span_s}")
        _check(self.n_future_frames % 4 == 0, "WindowConfig.n_future_frames must be a multiple of 4 (VAE temporal groups)")
        _check(len(self.contact_offsets) >= 1, "WindowConfig.contact_offsets must not be empty")
        _check(self.wrench_history >= 1, "WindowConfig.wrench_history must be >= 1")


@dataclass(frozen=True)
class ModelConfig:
    """HapticWAM network sizes and the paper's loss weights (Eqs. train-weights, aux-weights)."""
    dit_size: str = "tiny"            # key of hapticwam.models.dit.DIT_SIZES
    lora_rank: int = 16
    lora_alpha: float = 16.0
    vae_base_channels: int = 16
    text_dim: int = 128
    hht_width: int = 64
    acc_hidden: int = 128
    nu: float = 0.5                   # heteroscedastic weighting exponent
    lambda_a: float = 1.0
    lambda_v: float = 0.1
    lambda_c: float = 1.0
    lambda_e: float = 0.5
    lambda_w: float = 0.5
    lambda_g: float = 0.2
    lambda_sigma: float = 0.01
    n_candidates: int = 4             # inference: candidate chunks per replan
    flow_steps: int = 10              # inference: Euler steps
    # training noise levels of the WAM: tau = sigmoid(tau_logit_mean + N(0, 1)) (0: SD3 / Cosmos;
    # > 0 shifts updates towards high noise, where the chunk is predicted from the observations)
    tau_logit_mean: float = 0.0
    # what the action frames carry (hapticwam.models.contact_codec.encode_action_rows): "residual"
    # (chunk minus the last executed row: collapses to "repeat the last action"), "delta" or
    # "target" (pose targets relative to the commanded pose, as UMI; the paper predicts no residual)
    action_repr: str = "residual"
    # a frozen, separately pretrained object locator (hapticwam.models.locator) whose estimate of
    # the object's position from the scene image enters the proprio frame (beyond the paper)
    object_locator: bool = False
    # which scene image the locator reads: "current" (the frame of the replan) or "start" (the
    # episode's first frame, the object at rest and unoccluded: the shipped locator errs by ~2 mm
    # there and by ~20 mm once the gripper is within 4 cm of the object; beyond the paper)
    locator_frame: str = "current"
    # robot state, previous chunk (and the locator's estimate) as this many extra cross-attention
    # context tokens beside the task text: a global path to every token of every block (beyond the
    # paper, which reads them only through the HHT proprio frame); 0: off
    state_tokens: int = 0
    # the learning ladder's WAM-on-state variant: the simulator's object position (privileged, as
    # the BC rung 1) enters where the locator's estimate would; tells perception from learning
    privileged_object: bool = False
    # the same state vector as state_tokens (robot state, previous chunk, locator / privileged
    # object) as a trainable FiLM offset of the generated frames' adaLN modulation in every DiT
    # block and the final layer, as Diffusion Policy's U-Net takes its observation (the frozen
    # adaLN of a briefly pretrained backbone barely responds to its input: weights ~4e-3 RMS);
    # beyond the paper, which reads the state only through the HHT proprio frame; False: off
    state_film: bool = False
    # weight of the gripper channels in the action frames' flow loss (teacher L_act, the student's
    # L_beh and L_act), the other action channels 1, normalised to a mean of 1 so the term keeps
    # its scale; 1: the paper's unweighted loss (beyond the paper: a 2 mm aperture error decides
    # whether a 44 mm egg is held, 2 mm of position rarely decides anything)
    grip_loss_weight: float = 1.0
    # training only: Gaussian noise (m per row on the position deltas; the rotation deltas get
    # history_noise / 1 m rad) added to the previous chunk where the model *reads* it (HHT, state
    # FiLM / tokens, ACC), not where the action frames are encoded: in closed loop that chunk holds
    # the model's own rows, which jitter ~1.7 mm from row to row where the demonstrator's are
    # smooth, and the shipped teacher's sampled chunk errs 39 % more offline when its history
    # carries that jitter (beyond the paper; a fine-tune with 0.002 removed that sensitivity offline
    # and placed as often as without, README Session 11); 0: off
    history_noise: float = 0.0

    def __post_init__(self):
        _check(self.action_repr in ("residual", "delta", "target"),
               f"ModelConfig.action_repr must be 'residual', 'delta' or 'target', got {self.action_repr!r}")
        _check(self.lora_rank >= 1, f"ModelConfig.lora_rank must be >= 1, got {self.lora_rank}")
        _check(not (self.object_locator and self.privileged_object),
               "ModelConfig: object_locator and privileged_object are alternatives, not both")
        _check(self.locator_frame in LOCATOR_FRAMES,
               f"ModelConfig.locator_frame must be one of {LOCATOR_FRAMES}, got {self.locator_frame!r}")
        _check(isinstance(self.state_tokens, int) and self.state_tokens >= 0,
               f"ModelConfig.state_tokens must be an integer >= 0, got {self.state_tokens!r}")
        _check(self.grip_loss_weight > 0.0,
               f"ModelConfig.grip_loss_weight must be > 0, got {self.grip_loss_weight}")
        _check(isinstance(self.history_noise, (int, float)) and 0.0 <= self.history_noise < 0.05,
               f"ModelConfig.history_noise must be a number of metres in [0, 0.05), got {self.history_noise!r}")
        _check(0.0 <= self.nu <= 1.0, f"ModelConfig.nu must be in [0, 1], got {self.nu}")
        _check(self.n_candidates >= 1 and self.flow_steps >= 1, "ModelConfig.n_candidates and flow_steps must be >= 1")


@dataclass(frozen=True)
class PretrainConfig:
    """Frozen-backbone pretraining: the VAE on RGB + gel frames, then the DiT as a video world model."""
    vae_steps: int = 4000
    vae_batch: int = 16
    vae_lr: float = 1e-3
    backbone_steps: int = 20000
    backbone_batch: int = 16
    backbone_lr: float = 3e-4
    seed: int = 0


@dataclass(frozen=True)
class TrainConfig:
    """Teacher training (paper, Training and Inference) and the sim/rollout fine-tuning stage."""
    steps: int = 20000
    batch_size: int = 8
    lr_lora: float = 1e-4
    lr_new: float = 3e-4
    warmup: int = 500
    weight_decay: float = 0.01
    grad_clip: float = 1.0
    ema_decay: float = 0.999
    bf16: bool = True                 # autocast where the device supports it
    log_every: int = 10
    eval_every: int = 500
    ckpt_every: int = 500
    eval_batches: int = 8
    seed: int = 0
    # fine-tuning stage: "--finetune" multiplies the LRs by this and uses its own EMA/steps
    finetune_lr_scale: float = 0.2
    finetune_ema_decay: float = 0.995
    finetune_steps: int = 2000


@dataclass(frozen=True)
class DistillConfig:
    """Haptic-Imagination Distillation (Eq. student-weights) and the student's schedule."""
    steps: int = 1000
    batch_size: int = 8
    eta: float = 4.0
    rho: float = 1.0
    lambda_gt: float = 0.5
    lambda_sigma_ro: float = 1.0
    lr_lora: float = 1e-4
    lr_new: float = 3e-4
    warmup: int = 50
    ema_decay: float = 0.999
    teacher_flow_steps: int = 4       # Euler steps of the frozen-teacher samples per batch
    log_every: int = 10
    eval_every: int = 250
    ckpt_every: int = 250
    seed: int = 0


@dataclass(frozen=True)
class ExperimentConfig:
    name: str
    sim: SimConfig = field(default_factory=SimConfig)
    collect: CollectConfig = field(default_factory=CollectConfig)
    window: WindowConfig = field(default_factory=WindowConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    pretrain: PretrainConfig = field(default_factory=PretrainConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    distill: DistillConfig = field(default_factory=DistillConfig)

    def replace(self, section: str | None = None, **changes) -> "ExperimentConfig":
        """A copy with ``changes`` applied to ``section`` (or to top-level fields)."""
        if section is None:
            return dataclasses.replace(self, **changes)
        if not hasattr(self, section):
            raise ValueError(f"ExperimentConfig has no section {section!r}")
        return dataclasses.replace(self, **{section: dataclasses.replace(getattr(self, section), **changes)})

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def _ci() -> ExperimentConfig:
    return ExperimentConfig(
        name="ci",
        collect=CollectConfig(nominal=2, failures=1, seed=0, workers=1),
        pretrain=PretrainConfig(vae_steps=20, vae_batch=4, backbone_steps=20, backbone_batch=4),
        train=TrainConfig(steps=12, batch_size=2, warmup=2, log_every=2, eval_every=6, ckpt_every=6,
                          eval_batches=1, finetune_steps=4),
        distill=DistillConfig(steps=8, batch_size=2, warmup=2, log_every=2, eval_every=4, ckpt_every=4,
                              teacher_flow_steps=2),
    )


# The quick profile trains 50x fewer teacher updates (400) and 5x fewer HID updates (200) than
# the paper.  Measured on the quick dataset (48 validation windows, sampled chunk MSE vs
# repeating the last action, 3.08e-5): at the paper's learning rates (1e-4 LoRA / 3e-4 new
# modules) 400 updates gave 3.08e-5 (no better); 5e-4 / 1.5e-3 2.90e-5; 2e-3 for both groups
# 2.83e-5; and with the training noise levels shifted towards high noise (tau_logit_mean 1)
# 2.76e-5 and event macro-F1 0.66 (vs 0.16 at the paper's rates).  The paper profile keeps the
# paper's rates and the SD3 / Cosmos noise-level distribution.
QUICK_LR = 2e-3


# Since session 13 the quick profile (the main job) trains the recipe that places (README, sessions
# 6-12): 40 demonstrations per task, pose targets instead of residuals, the start-frame object
# locator, the state FiLM and start windows -- at the quick profile's update counts -- and the main
# job fits an action readout on each frozen WAM (hapticwam.train.readout).
QUICK_MODEL = dict(flow_steps=4, tau_logit_mean=1.0)    # the standard profile's model keeps only these


def _quick() -> ExperimentConfig:
    return ExperimentConfig(
        name="quick",
        collect=CollectConfig(nominal=40, failures=3, seed=0, workers=2),
        window=WindowConfig(windows_per_episode=32, anchor_tail_s=0.2, start_windows=10, start_span_s=1.5),
        # 4 Euler steps per replan (the paper gives no count): a quick evaluation is ~120 trials
        model=ModelConfig(**QUICK_MODEL, action_repr="target", object_locator=True, locator_frame="start",
                          state_film=True),
        pretrain=PretrainConfig(vae_steps=400, vae_batch=4, backbone_steps=500, backbone_batch=8),
        train=TrainConfig(steps=400, batch_size=8, lr_lora=QUICK_LR, lr_new=QUICK_LR, warmup=40, log_every=10,
                          eval_every=200, ckpt_every=100, eval_batches=6, finetune_steps=100),
        distill=DistillConfig(steps=200, batch_size=8, lr_lora=QUICK_LR, lr_new=QUICK_LR, warmup=20,
                              eval_every=100, ckpt_every=100),
    )


# The standard profile: what the learning ladder showed the WAMs need to act in closed loop, on
# 2 CPU cores in under two hours.  More demonstrations (40 nominal per task, ~1 s each), anchors
# that cover whole demonstrations (32 per episode, up to the end: release and retreat included),
# action frames that carry pose targets relative to the commanded pose instead of residuals
# against the last action, 5x the quick profile's teacher updates and 2x its HID updates.
# ModelConfig.object_locator (a pretrained object locator's estimate in the proprio frame) stays
# off: in session 5 a standard teacher with it placed 1/60 (the shipped one without it 0/60) and
# its grasp points still did not follow the object (tracking slope -0.02; the learning ladder).
def _standard() -> ExperimentConfig:
    q = _quick()
    return ExperimentConfig(
        name="standard",
        collect=CollectConfig(nominal=40, failures=3, seed=0, workers=2),
        window=WindowConfig(windows_per_episode=32, anchor_tail_s=0.2),
        model=ModelConfig(**QUICK_MODEL, action_repr="target"),
        pretrain=q.pretrain,
        train=dataclasses.replace(q.train, steps=2000, warmup=100, eval_every=500, ckpt_every=250),
        distill=dataclasses.replace(q.distill, steps=400, warmup=40, eval_every=200, ckpt_every=100),
    )


def _paper() -> ExperimentConfig:
    return ExperimentConfig(
        name="paper",
        collect=CollectConfig(nominal=250, failures=35, seed=0, workers=8),
        model=ModelConfig(dit_size="small"),
    )


PROFILES = {"ci": _ci, "quick": _quick, "standard": _standard, "paper": _paper}


def get_profile(name: str) -> ExperimentConfig:
    if name not in PROFILES:
        from hapticwam.errors import UsageError
        raise UsageError(f"unknown profile {name!r}; expected one of {sorted(PROFILES)}")
    return PROFILES[name]()
