"""Typed configs for every component and the named profiles ``ci``, ``quick``, ``standard``, ``paper``.

One configuration tree: :class:`ExperimentConfig` holds every section (sim, collect, window,
model, pretrain, train, distill, policy, eval, baseline), each setting is defined once, and
:data:`PROFILES` is the one profile table.  One code path: a profile only changes sizes and
counts.  ``get_profile(name)`` returns a fresh :class:`ExperimentConfig`;
``ExperimentConfig.replace(section, **kw)`` derives a variant without mutating the original and
``ExperimentConfig.override(["model.lora_rank=8"])`` applies the command line's ``--set`` items.
This module sits at the base of the package: it imports only :mod:`hapticwam.data.schema` and
:mod:`hapticwam.data.tasks` (the evaluation starts per task and profile).
"""
from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from typing import Mapping

from hapticwam.data import schema
from hapticwam.data.tasks import eval_seeds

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


# --- the deployed replan loop (hapticwam.policy.replan) -------------------------------------------

CHUNK = 16                                   # rows per sampled chunk
VETO_SOURCES = ("event", "acc", "max")


def _pcheck(cond: bool, field: str, msg: str) -> None:
    if not cond:
        raise ValueError(f"PolicyConfig.{field} {msg}")


@dataclass(frozen=True)
class PolicyConfig:
    """Replan-loop settings of the deployed HapticWAM teacher / student (paper, Training and Inference).

    One replan (:class:`hapticwam.policy.replan.HapticWAMPolicy`) does, in order:

    1. **Sample** ``n_candidates`` chunks ``(16, 7)`` in one batched ``HapticWAM.sample`` call with
       ``flow_steps`` Euler steps; ACC gets the package imagined at the previous replan (None at the
       first replan: the model self-generates it).
    2. **Screen** each candidate by its predicted contact and its descent (penalties, below); a
       candidate whose total penalty exceeds ``screen_reject`` is rejected (if every candidate is,
       none is: the least penalised wins).
    3. **Select** the surviving candidate with the highest score
       ``-(continuity_weight * d_cont + penalty_contact + penalty_descent)``, ``d_cont`` the distance
       of its first ``continuity_steps`` rows to the remainder of the previous plan (at the first
       replan: to the candidates' element-wise median, i.e. the most typical candidate).
    4. **Closing veto** on the chosen chunk.
    5. **Playback length** from the chosen candidate's predicted uncertainty.

    Screening penalties (what and why)
    ----------------------------------
    The contact package and the gripper command come out of the same joint sample, so a candidate
    whose imagined contact contradicts its own gripper command is an incoherent sample -- the
    failure that matters for grasping (closing on air, letting go of a held object):

    * ``penalty_contact = contact_weight * [close_cm * (1 - p_contact) + open_cm * p_held]``: closing
      (``close_cm``: how far, in cm, the chunk's smallest aperture lies below the current commanded
      aperture) while the event head predicts no contact at +1 s, or opening (``open_cm``) while it
      predicts the object still held (``p_held = p(hold) + p(slip)`` at +1 s).  ``p_contact`` is
      ``1 - p(none)`` of the candidate's event head at the first contact step (+1 s).
    * ``penalty_descent = descent_weight * max(0, descent_floor_z - min z) / 1 cm``: the
      end-effector polyline (current TCP + cumulative ``dpos``) descending below the height at which
      the fingertips reach the table (TCP at the pad centre, pads 36 mm long, so 18 mm; the default
      floor leaves 4 mm for pressing before penalising).

    Closing veto
    ------------
    A candidate *closes* when its smallest aperture lies more than ``veto_close_mm`` below the
    current commanded aperture.  It is *vetoed* when it closes while its contact probability is below
    ``veto_threshold``; ``veto_source`` picks that probability: ``"event"`` (``p_contact`` above, per
    candidate), ``"acc"`` (the ACC anticipatory gate g, shared by the candidates) or ``"max"`` (the
    larger of the two).  The executed chunk of a vetoed choice has its aperture rows held at the
    current aperture (``max(row, current)``: it may open, not close); its pose rows are unchanged.
    ``veto=False`` switches the veto off (flags are still recorded).

    Grip consensus (beyond the paper)
    ---------------------------------
    ``grip_consensus=True`` executes the chosen chunk's pose rows with the element-wise median of the
    surviving candidates' aperture rows.  The demonstrator's squeeze depends on hidden mass and
    friction that no observation shows before the lift, so each candidate's aperture is a draw from
    the demonstrators' spread of grips; their median is the more central grip (applied before the veto).

    Contact replan (beyond the paper)
    ---------------------------------
    ``contact_replan=True`` replans at the step after the gripper detects an object while closing
    (:class:`hapticwam.policy.base.GripContactTrigger`: the measured aperture stalls above the
    command -- proprioception, no touch sensing), whatever is left of the plan: the chunk that squeezes
    is then planned from an observation in contact, not from one before it.

    Pose smoothing (beyond the paper)
    ---------------------------------
    ``pose_smoothing=lam > 0`` executes the chosen chunk with its cumulative pose targets smoothed
    (:mod:`hapticwam.policy.smoothing`: an anchored Whittaker smoother, third differences): sampled
    rows jitter about 1.7 mm from row to row where the demonstrator holds still, and the TCP then
    wanders while the pads close.  The aperture rows are left as sampled.  Measured (README, *Session 11*):
    the TCP closes half as fast but higher, and the shipped pair places less; off by default.

    Uncertainty-dependent playback
    ------------------------------
    ``s`` = mean predicted log σ of the chosen candidate over the 3 contact steps and 7 groups.
    Rows executed before the next replan::

        n = n_execute                                   if s <= sigma_low
        n = min_execute                                 if s >= sigma_high
        n = round(n_execute - (s - sigma_low) / (sigma_high - sigma_low) * (n_execute - min_execute))

    ``sigma_low = 0`` is the uncertainty head's output at initialisation (σ = 1, a residual the size
    of the packed scale), so an untrained head plays the nominal 8 rows.

    Ablations (paper, Contact-Imagination Ablation): ``zero_contact`` clamps the generated contact
    frames to the zero package during sampling; ``zero_acc`` zeros only ACC's previous-package input.
    Both go straight to ``HapticWAM.sample``.
    """
    n_candidates: int = 4              # chunks per replan, one batched sample() call
    flow_steps: int = 10               # Euler steps of the sampler
    n_execute: int = 8                 # rows executed per replan at nominal confidence
    min_execute: int = 4               # rows executed per replan when uncertain
    sigma_low: float = 0.0             # mean log σ at or below which n_execute rows are played
    sigma_high: float = 0.75           # mean log σ at or above which min_execute rows are played
    grip_consensus: bool = False       # aperture rows: the median over the surviving candidates
    contact_replan: bool = False       # replan at the step after the gripper detects an object
    pose_smoothing: float = 0.0        # Whittaker smoothing (lam) of the chosen chunk's pose rows; 0: off
    veto: bool = True                  # apply the contact-probability closing veto
    veto_threshold: float = 0.5        # contact probability below which closing is vetoed
    veto_close_mm: float = 5.0         # aperture decrease over the chunk that counts as closing
    veto_source: str = "event"         # "event" (1 - p(none) at +1 s), "acc" (ACC gate) or "max"
    contact_weight: float = 1.0        # penalty per cm of gripper motion contradicting the package
    descent_weight: float = 1.0        # penalty per cm of descent below descent_floor_z
    descent_floor_z: float = 0.014     # m: lowest planned TCP height before the descent penalty
    screen_reject: float = 2.0         # total penalty above which a candidate is rejected
    continuity_weight: float = 1.0     # weight of d_cont in the score
    continuity_steps: int = 4          # leading rows compared with the previous plan's remainder
    continuity_pos_m: float = 0.01     # d_cont units: 1 cm of cumulative position,
    continuity_rot_rad: float = 0.1    # 0.1 rad of cumulative rotation,
    continuity_grip_m: float = 0.01    # 1 cm of aperture
    zero_contact: bool = False         # ablation: zero contact package during sampling
    zero_acc: bool = False             # ablation: zero ACC previous-package input
    seed: int = 0                      # sampling noise seed (reset(seed) overrides it)
    compile: bool = False              # compiled DiT kernels for the K-candidate sample (tens of
                                       # seconds to build; hapticwam.models.compiled)

    def __post_init__(self):
        _pcheck(isinstance(self.n_candidates, int) and self.n_candidates >= 1, "n_candidates",
               f"must be an integer >= 1, got {self.n_candidates!r}")
        _pcheck(isinstance(self.flow_steps, int) and self.flow_steps >= 1, "flow_steps",
               f"must be an integer >= 1, got {self.flow_steps!r}")
        _pcheck(isinstance(self.n_execute, int) and 1 <= self.n_execute <= CHUNK, "n_execute",
               f"must be an integer in [1, {CHUNK}], got {self.n_execute!r}")
        _pcheck(isinstance(self.min_execute, int) and 1 <= self.min_execute <= self.n_execute, "min_execute",
               f"must be an integer in [1, n_execute={self.n_execute}], got {self.min_execute!r}")
        for name in ("sigma_low", "sigma_high", "veto_threshold", "veto_close_mm", "contact_weight",
                     "descent_weight", "descent_floor_z", "screen_reject", "continuity_weight",
                     "continuity_pos_m", "continuity_rot_rad", "continuity_grip_m", "pose_smoothing"):
            v = getattr(self, name)
            _pcheck(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v), name,
                   f"must be a finite number, got {v!r}")
        _pcheck(self.sigma_high > self.sigma_low, "sigma_high",
               f"must be > sigma_low={self.sigma_low}, got {self.sigma_high}")
        _pcheck(0.0 <= self.veto_threshold <= 1.0, "veto_threshold", f"must be in [0, 1], got {self.veto_threshold}")
        _pcheck(self.veto_close_mm >= 0.0, "veto_close_mm", f"must be >= 0, got {self.veto_close_mm}")
        _pcheck(self.veto_source in VETO_SOURCES, "veto_source",
               f"must be one of {VETO_SOURCES}, got {self.veto_source!r}")
        for name in ("contact_weight", "descent_weight", "continuity_weight"):
            _pcheck(getattr(self, name) >= 0.0, name, f"must be >= 0, got {getattr(self, name)}")
        _pcheck(self.pose_smoothing >= 0.0, "pose_smoothing", f"must be >= 0, got {self.pose_smoothing}")
        _pcheck(self.screen_reject > 0.0, "screen_reject", f"must be > 0, got {self.screen_reject}")
        _pcheck(isinstance(self.continuity_steps, int) and 1 <= self.continuity_steps <= CHUNK, "continuity_steps",
               f"must be an integer in [1, {CHUNK}], got {self.continuity_steps!r}")
        for name in ("continuity_pos_m", "continuity_rot_rad", "continuity_grip_m"):
            _pcheck(getattr(self, name) > 0.0, name, f"must be > 0, got {getattr(self, name)}")
        for name in ("grip_consensus", "contact_replan", "veto", "zero_contact", "zero_acc", "compile"):
            _pcheck(isinstance(getattr(self, name), bool), name, f"must be a bool, got {getattr(self, name)!r}")
        _pcheck(isinstance(self.seed, int) and not isinstance(self.seed, bool), "seed",
               f"must be an integer, got {self.seed!r}")

    def playback_length(self, mean_log_sigma: float) -> int:
        """Rows to execute before the next replan for a mean predicted log σ (class docstring)."""
        s = float(mean_log_sigma)
        if not math.isfinite(s) or s >= self.sigma_high:
            return self.min_execute
        if s <= self.sigma_low:
            return self.n_execute
        frac = (s - self.sigma_low) / (self.sigma_high - self.sigma_low)
        return int(round(self.n_execute - frac * (self.n_execute - self.min_execute)))

    def replace(self, **changes) -> "PolicyConfig":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @staticmethod
    def from_dict(d: Mapping) -> "PolicyConfig":
        names = {f.name for f in dataclasses.fields(PolicyConfig)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"PolicyConfig.from_dict: unknown keys {unknown}")
        return PolicyConfig(**dict(d))


# --- closed-loop evaluation (hapticwam.eval.protocol, ablate, ladder) ----------------------------

@dataclass(frozen=True)
class EvalConfig:
    """What a profile changes in the evaluation: counts and sizes only (one code path).  The
    replan settings of the evaluated HapticWAM models are the experiment's ``policy`` section."""
    # starts per task; default: the paper's (the task registry's TaskSpec.eval_seeds["paper"])
    seeds: Mapping[str, tuple[int, ...]] = field(default_factory=lambda: eval_seeds("paper"))
    episode_seconds: float | None = None   # episode cap; None: the profile's SimConfig (14 s)
    ablation_starts: int = 10              # ablation: the first N starts per task (paper: ten)
    probe_episodes: int | None = None      # probe: at most N validation episodes (None: all)
    probe_window_s: float = 1.5            # probe: anchors in the last 1.5 s before the first close
    probe_spacing_s: float = 0.1           # probe: one anchor every 0.1 s
    close_step_mm: float = 3.0             # probe: a close is an aperture command step down > 3 mm

    def __post_init__(self):
        for task, seeds in self.seeds.items():
            if task not in schema.TASKS:
                raise ValueError(f"EvalConfig.seeds: unknown task {task!r}; expected one of {schema.TASKS}")
            if not seeds:
                raise ValueError(f"EvalConfig.seeds[{task!r}]: no seeds")
        if self.episode_seconds is not None and not self.episode_seconds > 1.0:
            raise ValueError(f"EvalConfig.episode_seconds must be > 1 s, got {self.episode_seconds}")
        if self.ablation_starts < 1:
            raise ValueError(f"EvalConfig.ablation_starts must be >= 1, got {self.ablation_starts}")
        if not (self.probe_window_s > 0 and self.probe_spacing_s > 0 and self.close_step_mm > 0):
            raise ValueError("EvalConfig.probe_window_s, probe_spacing_s and close_step_mm must be > 0")

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["seeds"] = {k: list(v) for k, v in self.seeds.items()}
        return d


# --- the Diffusion Policy baseline (hapticwam.train.dp) -----------------------------------------

DP_SIZE_NAMES = ("tiny", "paper")     # the keys of hapticwam.models.diffusion_policy.DP_SIZES (tested)


@dataclass(frozen=True)
class DPTrainConfig:
    """Diffusion Policy training schedule (Chi et al.: AdamW 1e-4, wd 1e-6, 500 warm-up, cosine, EMA)."""
    size: str = "tiny"                # key of hapticwam.models.diffusion_policy.DP_SIZES
    steps: int = 1500
    batch_size: int = 16
    lr: float = 5e-4
    weight_decay: float = 1e-6
    warmup: int = 100
    grad_clip: float = 1.0
    ema_decay: float = 0.999
    bf16: bool = True                 # autocast where the device supports it (CUDA)
    log_every: int = 10
    eval_every: int = 500
    ckpt_every: int = 500
    eval_batches: int = 4
    eval_batch_size: int = 8
    norm_windows: int = 256
    seed: int = 0

    def __post_init__(self):
        for name in ("steps", "batch_size", "log_every", "eval_every", "ckpt_every", "eval_batches",
                     "eval_batch_size", "norm_windows"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"DPTrainConfig.{name} must be an integer >= 1, got {v!r}")
        if not 0 <= self.warmup <= self.steps:
            raise ValueError(f"DPTrainConfig.warmup must be in [0, steps={self.steps}], got {self.warmup}")
        if self.lr <= 0:
            raise ValueError(f"DPTrainConfig.lr must be > 0, got {self.lr}")
        if self.size not in DP_SIZE_NAMES:
            raise ValueError(f"unknown Diffusion Policy size {self.size!r}; expected one of {sorted(DP_SIZE_NAMES)}")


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
    policy: PolicyConfig = field(default_factory=PolicyConfig)       # the deployed replan loop
    eval: EvalConfig = field(default_factory=EvalConfig)             # closed-loop evaluation
    baseline: DPTrainConfig = field(default_factory=DPTrainConfig)   # the Diffusion Policy baseline

    def replace(self, section: str | None = None, **changes) -> "ExperimentConfig":
        """A copy with ``changes`` applied to ``section`` (or to top-level fields)."""
        if section is None:
            return dataclasses.replace(self, **changes)
        if not hasattr(self, section):
            raise ValueError(f"ExperimentConfig has no section {section!r}")
        return dataclasses.replace(self, **{section: dataclasses.replace(getattr(self, section), **changes)})

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def override(self, items) -> "ExperimentConfig":
        """A copy with ``["section.field=value", ...]`` applied (``--set``): the value is parsed as
        JSON where it parses (``8``, ``true``, ``[48, 36]``, ``null``), else kept as a string, and
        checked by the section's own ``__post_init__``; a bad item is a one-line
        :class:`~hapticwam.errors.UsageError` naming it."""
        from hapticwam.errors import UsageError
        changes: dict[str, dict] = {}
        given: dict[str, list[str]] = {}
        for item in items:
            section, name, value = self._parse_override(item)
            changes.setdefault(section, {})[name] = value
            given.setdefault(section, []).append(item)
        cfg = self
        for section, kw in changes.items():          # a section is checked once, with all its items
            try:
                cfg = cfg.replace(section, **kw)
            except (ValueError, TypeError) as e:
                what = " ".join(f"--set {i!r}" for i in given[section])
                raise UsageError(f"{what}: {' '.join(str(e).split())}") from None
        return cfg

    def _parse_override(self, item: str) -> tuple[str, str, object]:
        from hapticwam.errors import UsageError
        sections = [f.name for f in dataclasses.fields(self) if f.name != "name"]
        key, sep, raw = str(item).partition("=")
        section, dot, name = key.strip().partition(".")
        if not (sep and dot and name):
            raise UsageError(f"--set {item!r}: expected SECTION.FIELD=VALUE, e.g. model.lora_rank=8")
        if section not in sections:
            raise UsageError(f"--set {item!r}: no section {section!r}; expected one of {sections}")
        sub = getattr(self, section)
        fields = [f.name for f in dataclasses.fields(sub)]
        if name not in fields:
            raise UsageError(f"--set {item!r}: {type(sub).__name__} has no field {name!r}; expected one of {fields}")
        try:
            value = json.loads(raw)
        except ValueError:
            value = raw
        value = _typed(getattr(sub, name), value)
        if value is _BAD:
            raise UsageError(f"--set {item!r}: {section}.{name} expects a {type(getattr(sub, name)).__name__}, "
                             f"got {raw!r}")
        return section, name, value


_BAD = object()


def _typed(current, value):
    """``value`` (parsed JSON) in the type of the field's ``current`` value, or ``_BAD``."""
    if current is None or value is None:
        return value
    if isinstance(current, bool):
        return value if isinstance(value, bool) else _BAD
    if isinstance(current, int):
        return value if isinstance(value, int) and not isinstance(value, bool) else _BAD
    if isinstance(current, float):
        return float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else _BAD
    if isinstance(current, str):
        return value if isinstance(value, str) else str(value)
    if isinstance(current, tuple):
        return tuple(value) if isinstance(value, list) else _BAD
    if isinstance(current, Mapping):
        if not isinstance(value, dict):
            return _BAD
        return {k: tuple(v) if isinstance(v, list) else v for k, v in value.items()}
    return value


def _ci() -> ExperimentConfig:
    return ExperimentConfig(
        name="ci",
        collect=CollectConfig(nominal=2, failures=1, seed=0, workers=1),
        pretrain=PretrainConfig(vae_steps=20, vae_batch=4, backbone_steps=20, backbone_batch=4),
        train=TrainConfig(steps=12, batch_size=2, warmup=2, log_every=2, eval_every=6, ckpt_every=6,
                          eval_batches=1, finetune_steps=4),
        distill=DistillConfig(steps=8, batch_size=2, warmup=2, log_every=2, eval_every=4, ckpt_every=4,
                              teacher_flow_steps=2),
        # tests / nbval: 2 Euler steps per replan, two starts per task, 3 s episodes
        policy=PolicyConfig(flow_steps=2),
        eval=EvalConfig(seeds=eval_seeds("ci"), episode_seconds=3.0, ablation_starts=2, probe_episodes=3),
        baseline=DPTrainConfig(steps=40, batch_size=8, lr=1e-3, warmup=4, ema_decay=0.99, log_every=5, eval_every=20,
                               ckpt_every=20, eval_batches=2, eval_batch_size=8, norm_windows=64),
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
        policy=PolicyConfig(flow_steps=QUICK_MODEL["flow_steps"]),
        # the README's main job: half the paper's starts, full-length episodes
        eval=EvalConfig(seeds=eval_seeds("quick"), ablation_starts=5),
        baseline=DPTrainConfig(),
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
        policy=q.policy,
        # the learning ladder's protocol: 20 starts on every task, 14 s episodes
        eval=EvalConfig(seeds=eval_seeds("standard"), ablation_starts=10),
        # the same model, 4000 updates (DP trains thousands of epochs; 1500 updates at batch 16 are
        # ~4 passes over the standard dataset's windows)
        baseline=DPTrainConfig(steps=4000, eval_every=1000, ckpt_every=500),
    )


def _paper() -> ExperimentConfig:
    return ExperimentConfig(
        name="paper",
        collect=CollectConfig(nominal=250, failures=35, seed=0, workers=8),
        model=ModelConfig(dit_size="small"),
        # the paper's protocol: 20 / 20 / 10 starts, ten ablation starts, every validation episode;
        # DP: 100,000 updates at batch 64, all parameters from scratch (263.0 M there, 265.0 M here)
        eval=EvalConfig(seeds=eval_seeds("paper")),
        baseline=DPTrainConfig(size="paper", steps=100_000, batch_size=64, lr=1e-4, warmup=500, ema_decay=0.9999,
                               log_every=50, eval_every=5000, ckpt_every=5000, eval_batches=16, eval_batch_size=16,
                               norm_windows=4096),
    )


PROFILES = {"ci": _ci, "quick": _quick, "standard": _standard, "paper": _paper}


def get_profile(name: str) -> ExperimentConfig:
    if name not in PROFILES:
        from hapticwam.errors import UsageError
        raise UsageError(f"unknown profile {name!r}; expected one of {sorted(PROFILES)}")
    return PROFILES[name]()
