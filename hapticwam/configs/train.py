"""Training schedules (paper, Training and Inference): backbone pretraining, the teacher, HID, the
Diffusion Policy baseline, and beyond the paper the object locator, the action readout and the
learning ladder's behaviour-cloning rungs."""
from __future__ import annotations

from dataclasses import dataclass

from hapticwam.configs.checks import check, positive_ints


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
    # Euler steps of offline sampling: the validation metrics (hapticwam.train.evaluation), the
    # action readout's self-generated package (hapticwam.train.readout); the closed loop's are
    # the policy section's flow_steps
    offline_flow_steps: int = 10

    def __post_init__(self):
        positive_ints(self, "steps", "batch_size", "offline_flow_steps")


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


# --- the Diffusion Policy baseline (hapticwam.train.dp) ------------------------------------------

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
        positive_ints(self, "steps", "batch_size", "log_every", "eval_every", "ckpt_every", "eval_batches",
                      "eval_batch_size", "norm_windows")
        if not 0 <= self.warmup <= self.steps:
            raise ValueError(f"DPTrainConfig.warmup must be in [0, steps={self.steps}], got {self.warmup}")
        if self.lr <= 0:
            raise ValueError(f"DPTrainConfig.lr must be > 0, got {self.lr}")
        if self.size not in DP_SIZE_NAMES:
            raise ValueError(f"unknown Diffusion Policy size {self.size!r}; expected one of {sorted(DP_SIZE_NAMES)}")


# --- beyond the paper: the object locator, the action readout, the BC rungs ---------------------

@dataclass(frozen=True)
class LocatorTrainConfig:
    """The object locator's schedule and training frames (hapticwam.train.locator; beyond the paper)."""
    steps: int = 3000
    batch_size: int = 64
    lr: float = 2e-3
    weight_decay: float = 1e-4
    crop: int = 2                      # px of random shift
    # train only on frames with the object at rest where it started, before any pad touches it
    # (the gripper's own position predicts the object's once it hovers at or holds it).  Measured
    # (session 5, 40 demonstrations per task): from afar (TCP > 10 cm away) 13.6 mm against 14.5 mm
    # for all frames and 25.4 mm for the mean start position, but useless near and in the grasp
    # (80 mm before-grasp mean), so off by default
    at_rest_only: bool = False
    # rendered start frames per task (the arm at home, the object where a fresh start puts it,
    # seeds from train.locator.START_SEED_BASE on): the only frames where the arm's pose says nothing about the
    # object.  Session 5: a locator trained on the demonstrations' frames answered the mean start
    # position whatever the object's (its error came from reading where the arm was heading);
    # trained on 1,500 start frames per task it follows a 3 cm shift within a few millimetres
    start_frames: int = 1500
    dataset_frames: bool = False       # train on the dataset's frames too (they teach the shortcut)
    # rendered frames per task with the arm near the object at a pose drawn independently of the
    # object's position (:func:`hapticwam.train.locator.near_frames`): the gripper beside, above and
    # around the object the way an approach and a grasp show it, but with no pose that tells where the object is.  The
    # start-frame locator never saw the gripper near the object (86.6 mm mean error before the
    # first touch).  Measured (session 9, 1,500 start + 1,500 near frames per task, 3,000 updates,
    # the shipped LocatorConfig): training loss 0.52 against 0.04, from afar 18.9 mm against 8.3 mm,
    # before the first touch 90.9 mm against 86.6 mm -- worse at this size; 0: off (the shipped locator)
    near_frames: int = 0
    seed: int = 0
    max_episodes: int | None = None    # per split (tests)
    # the locator estimates the object's yaw too (LocatorConfig.yaw; README, *Session 22*), for
    # a rung 2 with BCConfig.locator_yaw; off: the shipped position-only locator
    yaw: bool = False

    def __post_init__(self):
        positive_ints(self, "steps", "batch_size")
        check(isinstance(self.yaw, bool), f"LocatorTrainConfig.yaw must be true or false, got {self.yaw!r}")


@dataclass(frozen=True)
class ReadoutTrainConfig:
    """A frozen WAM's action readout: features and fit (hapticwam.train.readout; beyond the paper)."""
    steps: int = 4000
    batch_size: int = 256
    lr: float = 1e-3
    weight_decay: float = 1e-4
    feature_noise: float = 0.05          # Gaussian noise on the standardised inputs
    windows_per_episode: int = 40
    # extra windows per episode anchored around its closing (from 1 s before to its end;
    # :func:`hapticwam.train.readout.closing_span`): the phase that decides the grip is ~1 s of a ~12 s demonstration, so uniform
    # anchors put about 3 of 40 windows there
    close_windows: int = 0
    # beyond the paper: the quantile of the demonstrators' aperture the readout is fitted to (pinball
    # loss on the aperture channel; 0.5: the median, i.e. L1 as on the pose).  The demonstrator's squeeze
    # follows hidden mass and friction no observation shows before the lift; a lower quantile fits a
    # firmer grip.  Measured at 0.3 on the shipped student: fewer under-grasps, more crushes, no more
    # placements (README, *Session 15*)
    aperture_quantile: float = 0.5
    # beyond the paper: DAgger on the grip.  Every episode of ``--rollouts`` datasets (failed ones
    # too) joins the fit with the aperture of its rows in a grip relabelled by the scripted expert's
    # rule (:mod:`hapticwam.train.relabel`); a failed rollout's other rows carry no loss weight
    relabel_rollouts: bool = False
    batch_windows: int = 20              # windows per forward pass while extracting
    seed: int = 0
    max_episodes: int | None = None      # cap per split (tests)

    def __post_init__(self):
        positive_ints(self, "steps", "batch_size", "windows_per_episode", "batch_windows")
        positive_ints(self, "close_windows", minimum=0)
        check(self.lr > 0, f"ReadoutTrainConfig.lr must be > 0, got {self.lr}")
        check(isinstance(self.aperture_quantile, (int, float)) and not isinstance(self.aperture_quantile, bool)
              and 0.0 < self.aperture_quantile < 1.0,
              f"ReadoutTrainConfig.aperture_quantile must be in (0, 1), got {self.aperture_quantile!r}")
        check(isinstance(self.relabel_rollouts, bool),
              f"ReadoutTrainConfig.relabel_rollouts must be true or false, got {self.relabel_rollouts!r}")


@dataclass(frozen=True)
class DaggerConfig:
    """The main job's DAgger rounds on the grip (beyond the paper; README, *Session 18*): after a
    deployed WAM's readout is fitted on the demonstrations, each round rolls the current readout
    out on ``seeds_per_task`` new starts per task and refits the readout on the demonstrations and
    every round's rollouts so far, their grip relabelled by the scripted expert's force rule
    (``readout.relabel_rollouts``).  Round ``r`` (from 0) starts at seeds
    ``first_seed + 1000 r``, away from the evaluation (101-150), tuning (201-220), demonstration
    (1000+, 5000+) and main-job rollout (3001+) starts."""
    rounds: int = 0               # 0: the deployed WAMs are the demonstration-fitted readouts
    seeds_per_task: int = 20
    first_seed: int = 6001

    def __post_init__(self):
        positive_ints(self, "seeds_per_task", "first_seed")
        positive_ints(self, "rounds", minimum=0)
        check(self.seeds_per_task <= 1000, f"DaggerConfig.seeds_per_task must be <= 1000 (a round's starts are "
                                           f"1000 apart), got {self.seeds_per_task}")

    def seeds(self, round_index: int) -> range:
        """The rollout starts (per task) of round ``round_index`` (from 0)."""
        base = self.first_seed + 1000 * int(round_index)
        return range(base, base + self.seeds_per_task)


@dataclass(frozen=True)
class BCTrainConfig:
    """The learning ladder's behaviour-cloning rungs (hapticwam.train.bc; beyond the paper)."""
    steps: int = 4000
    batch_size: int | None = None   # None: 256 for the state rung, 64 for the image rung
    lr: float = 1e-3
    weight_decay: float = 1e-4
    feature_noise: float = 0.05     # Gaussian noise on standardised features (robustness to drift)
    seed: int = 0
    max_episodes: int | None = None  # cap on training episodes (tests)
    # relabelled rollouts (DAgger on the grip) get the expert's closing pace in their chunks too
    # (hapticwam.train.relabel.paced_chunks; README, *Session 22*)
    relabel_pace: bool = False

    def __post_init__(self):
        positive_ints(self, "steps", *(("batch_size",) if self.batch_size is not None else ()))
        check(self.lr > 0, f"BCTrainConfig.lr must be > 0, got {self.lr}")
        check(isinstance(self.relabel_pace, bool),
              f"BCTrainConfig.relabel_pace must be true or false, got {self.relabel_pace!r}")
