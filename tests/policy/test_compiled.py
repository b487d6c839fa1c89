"""Compiled DiT kernels (hapticwam.models.compiled) behind the policy's ``compile`` switch.

Here rather than under tests/models because it drives the policy fixtures (tiny random teacher /
student, an environment observation); one compile of the tiny DiT takes a few seconds.
"""
import numpy as np
import pytest
import torch

from hapticwam.models.compiled import CompiledBackbone
from hapticwam.models.lora import LoRALinear
from hapticwam.configs import PolicyConfig
from hapticwam.policy.replan import HapticWAMPolicy


@pytest.fixture(scope="module")
def compiled_pair(student):
    cfg = PolicyConfig(n_candidates=3, flow_steps=2)
    return HapticWAMPolicy(student, cfg), HapticWAMPolicy(student, cfg.replace(compile=True))


def test_frozen_snapshot_is_plain_linear_and_the_same_function(student):
    frozen = CompiledBackbone(student, 2, warmup=False).frozen.dit         # LoRA folded by merge_lora_
    assert any(isinstance(m, LoRALinear) for m in student.backbone.modules())   # the model keeps its LoRA
    assert not any(isinstance(m, LoRALinear) for m in frozen.modules())
    assert not any(p.requires_grad for p in frozen.parameters())
    B, F = 2, student.layout.n_frames
    g = torch.Generator().manual_seed(0)
    frames, tau = torch.randn(B, F, 16, 8, 8, generator=g), torch.rand(B, F, generator=g)
    text = torch.randn(B, 3, student.backbone.cfg.text_dim, generator=g)
    with torch.no_grad():
        a = student.backbone(frames, tau, student.frame_types, text, student.attn_mask)[0]
        b = frozen(frames, tau, student.frame_types, text, student.attn_mask)[0]
    torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)


def test_compiled_policy_gives_the_eager_chunks(compiled_pair, env_obs):
    eager, comp = compiled_pair
    assert comp.compiled is not None and comp.compiled.warmup_s > 0 and eager.compiled is None
    eager.reset()
    comp.reset()
    for _ in range(3):                                  # first replan (self-generated package) + two more
        a, b = eager.predict_action_chunk(env_obs), comp.predict_action_chunk(env_obs)
        np.testing.assert_allclose(b, a, atol=1e-5)
    # the K-candidate sample ran compiled (2 Euler steps per replan); the first replan's smaller
    # self-generated sample (batch 1) fell back to the eager backbone
    assert comp.compiled.calls["compiled"] == 3 * 2
    assert comp.compiled.calls["eager"] == 1


def test_compiled_backbone_falls_back_and_refuses_stale_weights(student):
    cb = CompiledBackbone(student, batch=2, warmup=False)
    F, N = student.layout.n_frames, student.attn_mask.shape[0]
    frames, tau = torch.zeros(2, F, 16, 8, 8), torch.zeros(2, F)
    text = torch.zeros(2, student.text.max_tokens, student.backbone.cfg.text_dim)
    with torch.enable_grad():                            # autograd: the eager backbone
        cb(frames, tau, student.frame_types, text, student.attn_mask, torch.zeros(2, N), torch.zeros(2))
    assert cb.calls == {"compiled": 0, "eager": 1}
    lora = next(m for m in student.backbone.modules() if isinstance(m, LoRALinear))
    with torch.no_grad():
        lora.lora_B.add_(0.0)                            # any in-place update bumps the version
        with pytest.raises(RuntimeError, match="parameters changed after compiling"):
            cb(frames, tau, student.frame_types, text, student.attn_mask)
    with pytest.raises(ValueError, match="batch must be >= 1"):
        CompiledBackbone(student, batch=0, warmup=False)
