"""The HapticWAM network's sizes, inputs and loss weights (paper, Method).  The sampler's settings
at deployment (candidates, Euler steps) are the policy section's (:class:`~hapticwam.configs.PolicyConfig`)."""
from __future__ import annotations

from dataclasses import dataclass

from hapticwam.configs.checks import check as _check

LOCATOR_FRAMES = ("current", "start")    # ModelConfig.locator_frame / BCConfig.locator_frame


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

