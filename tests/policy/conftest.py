"""Tiny random HapticWAM teacher / student and an environment-like observation for the policy tests."""
from __future__ import annotations

import pytest
import torch

from hapticwam.configs import ModelConfig, WindowConfig
from hapticwam.data.episode import Episode
from hapticwam.data.synthetic import synthetic_episode
from hapticwam.data.windows import make_window
from hapticwam.models.dit import DiT, DiTConfig, perturb_zero_init
from hapticwam.models.vae import CausalVideoVAE, VAEConfig
from hapticwam.models.wam import HapticWAM, student_from_teacher

TINY = ModelConfig(text_dim=32, hht_width=16, acc_hidden=16, lora_rank=4, lora_alpha=4.0)
GRID = (12, 9)      # small tactile grid (W, H): the model resizes it


def tiny_teacher(seed: int = 0) -> HapticWAM:
    """A tiny teacher whose adaLN-Zero / final layers are randomised (as after pretraining), so
    samples depend on their inputs."""
    torch.manual_seed(seed)
    dit = DiT(DiTConfig(width=32, depth=2, heads=2, text_dim=32))
    perturb_zero_init(dit, torch.Generator().manual_seed(seed + 1), std=0.05)
    return HapticWAM(TINY, student=False, vae=CausalVideoVAE(VAEConfig(base_channels=8)), dit=dit).eval()


@pytest.fixture(scope="session")
def teacher() -> HapticWAM:
    return tiny_teacher()


@pytest.fixture(scope="session")
def student(teacher) -> HapticWAM:
    return student_from_teacher(teacher).eval()


@pytest.fixture(scope="session")
def env_obs() -> dict:
    """An observation with the keys and shapes of ``HapticEnv`` (student + teacher keys)."""
    ep = Episode(*synthetic_episode("waffles", 0, "nominal", tactile_grid=GRID), None)
    w = make_window(ep, 1.0, WindowConfig())
    return {"rgb": w["rgb"][0], "robot_state": w["robot_state"], "wrench_hist": w["wrench_hist"],
            "prev_action": w["prev_chunk"][-1].copy(), "t": 1.0, "task": "waffles",
            **{k: w[k] for k in ("gel", "fields", "fields_prev", "contact_state")}}
