"""A tiny random student checkpoint shared by the protocol and ablation tests."""
from __future__ import annotations

import pytest
import torch

from hapticwam.configs import ModelConfig
from hapticwam.models.dit import DiT, DiTConfig, perturb_zero_init
from hapticwam.models.vae import CausalVideoVAE, VAEConfig
from hapticwam.models.wam import HapticWAM, student_from_teacher
from hapticwam.checkpoint import save_checkpoint


@pytest.fixture(scope="session")
def student_dir(tmp_path_factory):
    """A tiny random student (as tests/policy/conftest.py builds its teacher, then HID-initialised),
    saved as a checkpoint."""
    torch.manual_seed(0)
    dit = DiT(DiTConfig(width=32, depth=2, heads=2, text_dim=32))
    perturb_zero_init(dit, torch.Generator().manual_seed(1), std=0.05)
    cfg = ModelConfig(text_dim=32, hht_width=16, acc_hidden=16, lora_rank=4, lora_alpha=4.0)
    teacher = HapticWAM(cfg, student=False, vae=CausalVideoVAE(VAEConfig(base_channels=8)), dit=dit).eval()
    s = student_from_teacher(teacher).eval()
    d = tmp_path_factory.mktemp("ckpt") / "student"
    save_checkpoint(d, s, "student", s.checkpoint_config(), s.normalizers())
    return d
