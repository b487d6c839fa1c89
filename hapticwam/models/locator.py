"""Object locator: the scene image -> the object's position, a perception module pretrained apart.

    loc = ObjectLocator(LocatorConfig())                  # weights from hapticwam.train.locator
    pos = loc(rgb_uint8, task_id)                          # (B, H, W, 3), (B,) -> (B, 3) metres
    feats = loc.features(rgb_uint8, task_id, tcp)          # (B, 6) standardised, for the policy

Why it exists (beyond the paper).  The paper's teacher localises the object through a video
foundation model pretrained on internet-scale video; this workbench's frozen backbone is a tiny
DiT pretrained on a few hundred simulated episodes, and with it the teacher and student learned
to reach the *mean* grasp point whatever the object's position (closed loop: grasp points within
a few millimetres of one spot while the objects spread over 5 cm; the learning ladder's rung 2).
The locator is a small CNN with spatial soft-argmax keypoints (robomimic's visual encoder) and a
linear head, trained by regression on the simulator's object position (a training-time label only:
at deployment it reads the 64 x 64 scene image and the task, nothing privileged).  Frozen inside a
HapticWAM (``ModelConfig.object_locator``), its estimate enters the proprio frame as two 3-vectors:
the estimated object position and its offset from the TCP, each standardised.

The module stores its label statistics (``pos_mean``, ``pos_std``) as buffers, so a checkpoint
carries everything inference needs.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from hapticwam.data.tasks import model_tasks

OFFSET_SCALE_M = 0.05              # standardisation of (estimate - TCP)
FEATURE_DIM = 6                    # [standardised estimate (3), (estimate - TCP) / OFFSET_SCALE_M (3)]
YAW_DIM = 2                        # LocatorConfig.yaw: (cos 2 yaw, sin 2 yaw) of the estimate


def quat_yaw(quat: np.ndarray) -> np.ndarray:
    """(B, 4) wxyz quaternions -> (B,) yaw (rad) of the body's x axis in the plane."""
    q = np.asarray(quat, np.float64).reshape(-1, 4)
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def half_turn_deg(d: np.ndarray) -> np.ndarray:
    """Yaw differences (rad) -> their size in degrees modulo a half turn, in [0, 90]."""
    return np.degrees(np.abs((np.asarray(d, np.float64) + np.pi / 2) % np.pi - np.pi / 2))


def yaw_target(quat: np.ndarray) -> np.ndarray:
    """(B, 4) wxyz object quaternions (turned about the vertical only) -> (B, 2) ``(cos 2 yaw, sin 2 yaw)``."""
    yaw = quat_yaw(quat)
    return np.stack([np.cos(2 * yaw), np.sin(2 * yaw)], 1).astype(np.float32)


def _unit(v: torch.Tensor) -> torch.Tensor:
    return v / v.norm(dim=1, keepdim=True).clamp_min(1e-6)


def yaw_of(cs2: np.ndarray) -> np.ndarray:
    """(B, 2) ``(cos 2 yaw, sin 2 yaw)`` -> (B,) yaw in (-pi/2, pi/2] (rad)."""
    cs2 = np.asarray(cs2, np.float64).reshape(-1, 2)
    return 0.5 * np.arctan2(cs2[:, 1], cs2[:, 0])


@dataclass(frozen=True)
class LocatorConfig:
    keypoints: int = 32            # soft-argmax maps
    channels: int = 16             # conv width (32 x 32 maps: the cost of every replan and update)
    hidden: int = 128              # head width
    # also the object's yaw, as (cos 2 yaw, sin 2 yaw): every object's grip repeats every half turn
    # (README, *Session 22*: rung 2 without it closes ~11 degrees off the box it grips)
    yaw: bool = False

    def __post_init__(self):
        for name in ("keypoints", "channels", "hidden"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 1):
                raise ValueError(f"LocatorConfig.{name} must be an integer >= 1, got {v!r}")
        if not isinstance(self.yaw, bool):
            raise ValueError(f"LocatorConfig.yaw must be true or false, got {self.yaw!r}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def _image_tensor(rgb: torch.Tensor) -> torch.Tensor:
    """uint8 ``(B, H, W, 3)`` or float ``(B, 3, H, W)`` in [0, 255] -> float ``(B, 3, 64, 64)`` in [-1, 1]."""
    if rgb.dim() != 4:
        raise ValueError(f"ObjectLocator: rgb must be (B, H, W, 3) or (B, 3, H, W), got {tuple(rgb.shape)}")
    x = rgb.permute(0, 3, 1, 2) if rgb.shape[-1] == 3 else rgb
    x = x.float()
    if x.shape[-2:] != (64, 64):
        x = nn.functional.interpolate(x, size=(64, 64), mode="bilinear", align_corners=False)
    return x / 127.5 - 1.0


def soft_argmax_keypoints(x: torch.Tensor) -> torch.Tensor:
    """Keypoint maps ``(B, K, H, W)`` -> ``(B, 3K)``: the soft-argmax x and y of each map in
    [-1, 1], then each map's peak logit (robomimic's spatial soft-argmax)."""
    B, K, H, W = x.shape
    p = torch.softmax(x.flatten(2), -1).view(B, K, H, W)
    xs = torch.linspace(-1, 1, W, device=x.device)
    ys = torch.linspace(-1, 1, H, device=x.device)
    kx = (p.sum(2) * xs).sum(-1)                                               # (B, K)
    ky = (p.sum(3) * ys).sum(-1)
    return torch.cat([kx, ky, x.flatten(2).amax(-1)], 1)


class ObjectLocator(nn.Module):
    """(B, H, W, 3) uint8 scene image + task id -> (B, 3) estimated object position (m).

    ``tasks``: the task names of the one-hot, in order (the task id is a position in it; default
    every registered task); the checkpoint stores them (``hapticwam.data.tasks.checkpoint_tasks``)."""

    def __init__(self, cfg: LocatorConfig | None = None, tasks=None):
        super().__init__()
        self.cfg = cfg = cfg or LocatorConfig()
        self.tasks = model_tasks(tasks)
        c = cfg.channels
        self.conv = nn.Sequential(                                   # 64 -> 32 x 32 keypoint maps
            nn.Conv2d(3, c, 5, 2, 2), nn.GELU(), nn.Conv2d(c, c, 3, 1, 1), nn.GELU(),
            nn.Conv2d(c, c, 3, 1, 1), nn.GELU(), nn.Conv2d(c, cfg.keypoints, 3, 1, 1))
        n_tasks = len(self.tasks)
        self.head = nn.Sequential(nn.Linear(3 * cfg.keypoints + n_tasks, cfg.hidden), nn.GELU(),
                                  nn.Linear(cfg.hidden, 3 + (YAW_DIM if cfg.yaw else 0)))
        self.register_buffer("pos_mean", torch.zeros(3))
        self.register_buffer("pos_std", torch.ones(3))

    def keypoints(self, rgb: torch.Tensor) -> torch.Tensor:
        """``(B, 3K)``: soft-argmax x, y in [-1, 1] and the peak logit of each map."""
        return soft_argmax_keypoints(self.conv(_image_tensor(rgb)))             # (B, 3K)

    def outputs(self, rgb: torch.Tensor, task_id: torch.Tensor) -> torch.Tensor:
        """``(B, 3)`` or with ``cfg.yaw`` ``(B, 5)``: the standardised position estimate, then the
        raw ``(cos 2 yaw, sin 2 yaw)`` estimate."""
        onehot = nn.functional.one_hot(task_id.long().reshape(-1), len(self.tasks)).float()
        return self.head(torch.cat([self.keypoints(rgb), onehot.to(rgb.device)], 1))

    def standardized(self, rgb: torch.Tensor, task_id: torch.Tensor) -> torch.Tensor:
        """``(B, 3)`` the estimate in units of the training labels' standard deviation."""
        return self.outputs(rgb, task_id)[:, :3]

    def yaw(self, rgb: torch.Tensor, task_id: torch.Tensor) -> torch.Tensor:
        """``(B, 2)`` the estimated ``(cos 2 yaw, sin 2 yaw)``, scaled to unit length (``cfg.yaw``)."""
        if not self.cfg.yaw:
            raise ValueError("ObjectLocator.yaw: this locator was trained without yaw (LocatorConfig.yaw)")
        return _unit(self.outputs(rgb, task_id)[:, 3:])

    def forward(self, rgb: torch.Tensor, task_id: torch.Tensor) -> torch.Tensor:
        return self.standardized(rgb, task_id) * self.pos_std + self.pos_mean   # (B, 3) m

    def features(self, rgb: torch.Tensor, task_id: torch.Tensor, tcp: torch.Tensor,
                 with_yaw: bool = False) -> torch.Tensor:
        """``(B, FEATURE_DIM)`` what a policy reads: the standardised estimate and
        ``(estimate - tcp) / OFFSET_SCALE_M`` (``tcp (B, 3)`` m); ``with_yaw`` (a ``cfg.yaw``
        locator): then the unit ``(cos 2 yaw, sin 2 yaw)`` estimate, ``(B, FEATURE_DIM + YAW_DIM)``."""
        if with_yaw and not self.cfg.yaw:
            raise ValueError("ObjectLocator.features: with_yaw needs a locator trained with yaw (LocatorConfig.yaw)")
        out = self.outputs(rgb, task_id)
        z = out[:, :3]
        pos = z * self.pos_std + self.pos_mean
        parts = [z, (pos - tcp.float()) / OFFSET_SCALE_M]
        if with_yaw:
            parts.append(_unit(out[:, 3:]))
        return torch.cat(parts, 1)
