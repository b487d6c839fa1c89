"""The latent sequence layout ``z = [z_obs | z_video | z_contact | z_action]`` (paper Eq. layout).

Every group is made of latent *frames* of shape ``(LATENT_C, LATENT_H, LATENT_W)``:

* teacher, 14 frames: obs = [rgb0, gel, mech, proprio] | video x3 | contact x3 | action x4
* student, 12 frames: obs = [rgb0, proprio]            | video x3 | contact x3 | action x4

``rgb0`` is the VAE latent of the current scene image (the first, causal VAE latent),
``gel`` the two fingertips' VAE gel latents fused by a pointwise conv, ``mech`` the
FiLM-modulated mechanics encoding, ``proprio`` robot state + wrench history + previous
executed chunk.  The student deletes the gel and mech frames (14 -> 12).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

LATENT_C = 16
LATENT_H = 8
LATENT_W = 8
RGB_SIZE = (64, 64)          # scene images are encoded at this (H, W): 8x spatial compression
N_VIDEO = 3                  # 12 future frames at 4 Hz -> 3 latents (4x temporal compression)
N_CONTACT = 3                # contact package at +1, +2, +3 s
N_ACTION = 4                 # 16 actions, four time steps per frame
ACTIONS_PER_FRAME = 4
N_GEN = N_VIDEO + N_CONTACT + N_ACTION   # generated frames (10)

# frame type ids (used for type embeddings, masks and the ACC key bias)
OBS_RGB, OBS_GEL, OBS_MECH, OBS_PROPRIO, VIDEO, CONTACT, ACTION = range(7)
FRAME_TYPE_NAMES = ("obs_rgb", "obs_gel", "obs_mech", "obs_proprio", "video", "contact", "action")
N_FRAME_TYPES = len(FRAME_TYPE_NAMES)


@dataclass(frozen=True)
class Layout:
    """Frame types of one sequence and the index ranges of its groups."""
    frame_types: tuple[int, ...]

    @staticmethod
    def teacher() -> "Layout":
        return Layout((OBS_RGB, OBS_GEL, OBS_MECH, OBS_PROPRIO)
                      + (VIDEO,) * N_VIDEO + (CONTACT,) * N_CONTACT + (ACTION,) * N_ACTION)

    @staticmethod
    def student() -> "Layout":
        return Layout((OBS_RGB, OBS_PROPRIO)
                      + (VIDEO,) * N_VIDEO + (CONTACT,) * N_CONTACT + (ACTION,) * N_ACTION)

    @property
    def n_frames(self) -> int:
        return len(self.frame_types)

    def indices(self, *types: int) -> list[int]:
        return [i for i, t in enumerate(self.frame_types) if t in types]

    @property
    def obs(self) -> list[int]:
        return self.indices(OBS_RGB, OBS_GEL, OBS_MECH, OBS_PROPRIO)

    @property
    def video(self) -> list[int]:
        return self.indices(VIDEO)

    @property
    def contact(self) -> list[int]:
        return self.indices(CONTACT)

    @property
    def action(self) -> list[int]:
        return self.indices(ACTION)

    @property
    def generated(self) -> list[int]:
        return self.indices(VIDEO, CONTACT, ACTION)

    @property
    def is_teacher(self) -> bool:
        return OBS_GEL in self.frame_types

    @property
    def haptic(self) -> list[int]:
        """Frames whose keys receive the ACC typed bias: tactile/contact frames for the
        teacher, contact/proprioceptive frames for the student (paper, ACC)."""
        if self.is_teacher:
            return self.indices(OBS_GEL, OBS_MECH, CONTACT)
        return self.indices(OBS_PROPRIO, CONTACT)

    def frame_types_tensor(self) -> torch.Tensor:  # (F,) int64
        return torch.tensor(self.frame_types, dtype=torch.long)


def structural_mask(layout: Layout, tokens_per_frame: int) -> torch.Tensor:
    """Boolean attention mask ``(N, N)`` (True = may attend), N = frames x tokens_per_frame.

    Contact and action queries cannot attend to generated-video keys; everything else is
    unmasked (observation rows included, as in the paper).
    """
    ft = torch.tensor(layout.frame_types).repeat_interleave(tokens_per_frame)   # (N,)
    q_blocked = (ft == CONTACT) | (ft == ACTION)                                # (N,)
    k_video = ft == VIDEO                                                       # (N,)
    return ~(q_blocked[:, None] & k_video[None, :])                             # (N, N)


def token_frame_types(layout: Layout, tokens_per_frame: int) -> torch.Tensor:
    """Frame type of every token, ``(N,)``."""
    return torch.tensor(layout.frame_types).repeat_interleave(tokens_per_frame)
