import pytest
import torch
from torch import nn

from hapticwam.models import layout as L
from hapticwam.models.dit import DiT, DiTConfig
from hapticwam.models.lora import DIT_TARGETS, LoRALinear, apply_lora, lora_parameters, set_merge_at_inference



def _trained_like_dit(seed=0):
    torch.manual_seed(seed)
    model = DiT(DiTConfig(width=64, depth=2, heads=4, text_dim=32))
    with torch.no_grad():  # non-zero adaLN / final weights so that every block contributes
        for b in model.blocks:
            b.adaLN_modulation[-1].weight.normal_(0, 0.05)
        model.final_layer.linear.weight.normal_(0, 0.05)
        model.final_layer.adaLN_modulation[-1].weight.normal_(0, 0.05)
    return model


def _inputs(B=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    layout = L.Layout.student()
    F = layout.n_frames
    return (torch.randn(B, F, 16, 8, 8, generator=g), torch.rand(B, F, generator=g),
            layout.frame_types_tensor(), torch.randn(B, 4, 32, generator=g))


def test_lora_linear_is_identity_at_init_and_scales():
    torch.manual_seed(0)
    base = nn.Linear(12, 7)
    lin = LoRALinear(base, rank=4, alpha=8.0)
    x = torch.randn(3, 12)
    assert torch.equal(lin(x), base(x))
    assert lin.scaling == 2.0 and lin.lora_A.shape == (4, 12) and lin.lora_B.shape == (7, 4)
    with torch.no_grad():
        lin.lora_B.normal_()
    torch.testing.assert_close(lin(x), x @ (base.weight + lin.delta_weight()).t() + base.bias)
    with pytest.raises(TypeError):
        LoRALinear(nn.Conv1d(2, 2, 1))


def test_apply_lora_on_dit_output_unchanged_counts_and_grads():
    model = _trained_like_dit()
    frames, tau, ft, text = _inputs()
    before, _ = model(frames, tau, ft, text)
    n_base = sum(p.numel() for p in model.parameters())
    report = apply_lora(model, rank=4, alpha=4.0)
    after, _ = model(frames, tau, ft, text)
    assert torch.equal(after, before)
    # 2 blocks x (attn.qkv, attn.proj, cross.q, cross.kv, cross.proj, mlp.fc1, mlp.fc2)
    assert len(report.wrapped) == 14
    assert "blocks.0.attn.qkv" in report.wrapped and "blocks.1.mlp.fc2" in report.wrapped
    shapes = {"attn.qkv": (64, 192), "attn.proj": (64, 64), "cross.q": (64, 64), "cross.kv": (32, 128),
              "cross.proj": (64, 64), "mlp.fc1": (64, 256), "mlp.fc2": (256, 64)}
    expected = 2 * sum(4 * (i + o) for i, o in shapes.values())
    assert report.trainable == expected == 2 * 4 * (256 + 128 + 128 + 160 + 128 + 320 + 320)
    assert report.total == n_base + report.trainable and report.frozen == n_base
    trainable = {n for n, p in model.named_parameters() if p.requires_grad}
    assert trainable and all(n.endswith(("lora_A", "lora_B")) for n in trainable)
    assert len(lora_parameters(model)) == 28
    # adaLN modulation and embeddings stay plain frozen linears
    assert isinstance(model.blocks[0].adaLN_modulation[-1], nn.Linear)


def test_gradient_step_changes_output_and_base_stays_fixed():
    model = _trained_like_dit()
    frames, tau, ft, text = _inputs()
    apply_lora(model, rank=4)
    base_state = {k: v.clone() for k, v in model.state_dict().items() if "lora_" not in k}
    before, _ = model(frames, tau, ft, text)
    opt = torch.optim.Adam(lora_parameters(model), lr=1e-2)
    target = torch.randn_like(before)
    loss = ((model(frames, tau, ft, text)[0] - target) ** 2).mean()
    loss.backward()
    assert all(p.grad is None for n, p in model.named_parameters() if "lora_" not in n)
    assert any(p.grad is not None and p.grad.abs().max() > 0 for p in lora_parameters(model))
    opt.step()
    after, _ = model(frames, tau, ft, text)
    assert (after - before).abs().max() > 1e-4
    assert ((after - target) ** 2).mean() < loss
    for k, v in model.state_dict().items():
        if "lora_" not in k:
            assert torch.equal(v, base_state[k]), k


def test_custom_targets_and_errors():
    mlp = nn.Sequential()
    mlp.add_module("fc1", nn.Linear(4, 8))
    mlp.add_module("act", nn.ReLU())
    mlp.add_module("head", nn.Linear(8, 2))
    report = apply_lora(mlp, rank=2, alpha=2.0, targets=("fc1",))
    assert report.wrapped == ["fc1"] and report.trainable == 2 * (4 + 8)
    assert isinstance(mlp.head, nn.Linear) and not mlp.head.weight.requires_grad
    with pytest.raises(ValueError, match="found no nn.Linear"):
        apply_lora(nn.Sequential(nn.ReLU()), targets=DIT_TARGETS)


def test_inference_uses_the_merged_weight_and_follows_updates():
    torch.manual_seed(0)
    lin = LoRALinear(nn.Linear(12, 8), rank=4, alpha=8.0)
    with torch.no_grad():
        lin.lora_B.normal_()
    x = torch.randn(5, 12)
    train_out = lin(x)                                     # autograd path: W x + s B A x
    with torch.no_grad():
        merged = lin(x)
        assert torch.allclose(merged, train_out, atol=1e-5)
        assert torch.allclose(lin.merged_weight(), lin.base.weight + lin.delta_weight())
        first = lin.merged_weight()
        assert lin.merged_weight() is first                # cached while nothing changes
        lin.lora_B.mul_(2.0)                               # an in-place update (as the EMA does)
        assert lin.merged_weight() is not first
        assert torch.allclose(lin(x), lin.base(x) + 2 * (train_out - lin.base(x)), atol=1e-5)
    # load_state_dict invalidates too
    other = LoRALinear(nn.Linear(12, 8), rank=4, alpha=8.0)
    with torch.no_grad():
        _ = other(x)
        other.load_state_dict(lin.state_dict())
        assert torch.allclose(other(x), lin(x), atol=1e-6)


def test_merge_at_inference_is_per_layer():
    torch.manual_seed(0)
    model = nn.Sequential(LoRALinear(nn.Linear(12, 8), rank=4), LoRALinear(nn.Linear(8, 4), rank=4))
    with torch.no_grad():
        for m in model:
            m.lora_B.normal_()
    x = torch.randn(5, 12)
    train_out = model(x)
    assert set_merge_at_inference(model, False) == 2
    with torch.no_grad():
        two_path = model(x)
        assert all(m._merged is None for m in model)       # the merged weight was never built
        set_merge_at_inference(model[1], True)             # one layer only
        mixed = model(x)
        assert model[0]._merged is None and model[1]._merged is not None
    assert torch.allclose(two_path, train_out, atol=1e-6) and torch.allclose(mixed, train_out, atol=1e-5)
