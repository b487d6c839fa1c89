import pytest
import torch

from hapticwam.models import layout as L
from hapticwam.models.dit import (DIT_SIZES, DiT, DiTConfig, VideoBackbone, dit_config, frame_times,
                                  perturb_zero_init, video_pretrain_loss)
from hapticwam.models.flow import RectifiedFlow

TINY = DIT_SIZES["tiny"]
SMALL_TEST = DiTConfig(width=64, depth=3, heads=4, text_dim=32)



def _inputs(layout: L.Layout, B=2, text_dim=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    F = layout.n_frames
    frames = torch.randn(B, F, 16, 8, 8, generator=g)
    tau = torch.rand(B, F, generator=g)
    tau[:, layout.obs] = 0.0
    text = torch.randn(B, 5, text_dim, generator=g)
    return frames, tau, layout.frame_types_tensor(), text


def _randomize_zero_init(model: DiT, std=0.05, seed=1):
    """Give the adaLN-Zero / final weights values, as after training."""
    perturb_zero_init(model, torch.Generator().manual_seed(seed), std=std)
    return model


def test_shapes_and_protocol():
    torch.manual_seed(0)
    model = DiT(SMALL_TEST)
    for layout in (L.Layout.teacher(), L.Layout.student()):
        frames, tau, ft, text = _inputs(layout)
        v, h = model(frames, tau, ft, text, L.structural_mask(layout, model.tokens_per_frame))
        assert v.shape == frames.shape
        assert h.shape == (2, layout.n_frames, 16, 64)
    assert isinstance(model, VideoBackbone)
    assert (model.depth, model.width, model.latent_channels, model.latent_hw, model.tokens_per_frame) \
        == (3, 64, 16, (8, 8), 16)
    # zero-initialised final layer: the untrained network predicts zero velocity
    assert torch.count_nonzero(v) == 0


def test_each_block_is_identity_at_init():
    torch.manual_seed(0)
    model = DiT(SMALL_TEST)
    layout = L.Layout.teacher()
    frames, tau, ft, text = _inputs(layout)
    x = model.patchify(frames) + model.embed_positions(ft)[None]
    c = model.t_embedder(tau.reshape(-1)).view(2, layout.n_frames, 64)
    assert c.abs().max() > 0
    for block in model.blocks:
        y, _ = block(x, c, text)
        assert torch.equal(y, x)
    _randomize_zero_init(model)
    y, _ = model.blocks[0](x, c, text)
    assert (y - x).abs().max() > 1e-3


def test_structural_mask_blocks_contact_and_action_queries_from_video_keys():
    torch.manual_seed(0)
    model = _randomize_zero_init(DiT(SMALL_TEST))
    layout = L.Layout.teacher()
    T = model.tokens_per_frame
    frames, tau, ft, text = _inputs(layout)
    mask = L.structural_mask(layout, T)
    with torch.no_grad():
        v, h, attns = model(frames, tau, ft, text, mask, return_attn=True)
    tok = L.token_frame_types(layout, T)
    q_ca = (tok == L.CONTACT) | (tok == L.ACTION)
    k_vid = tok == L.VIDEO
    assert len(attns) == model.depth
    for a in attns:
        assert a.shape == (2, 4, layout.n_frames * T, layout.n_frames * T)
        torch.testing.assert_close(a.sum(-1), torch.ones(a.shape[:-1]))
        assert torch.count_nonzero(a[:, :, q_ca][:, :, :, k_vid]) == 0        # exactly zero
        assert float(a[:, :, k_vid][:, :, :, k_vid].sum(-1).min()) > 0.05     # video attends video
        assert float(a[:, :, q_ca][:, :, :, ~k_vid].sum(-1).min()) > 0.999
    # the explicit path matches the fused scaled_dot_product_attention path
    with torch.no_grad():
        v2, h2 = model(frames, tau, ft, text, mask)
    torch.testing.assert_close(v2, v, rtol=0, atol=1e-5)
    torch.testing.assert_close(h2, h, rtol=0, atol=1e-5)


@pytest.mark.parametrize("use_mask", [True, False])
def test_key_bias_with_zero_scale_is_exactly_no_bias(use_mask):
    torch.manual_seed(0)
    model = _randomize_zero_init(DiT(SMALL_TEST)).eval().requires_grad_(False)
    layout = L.Layout.student()
    frames, tau, ft, text = _inputs(layout)
    N = layout.n_frames * model.tokens_per_frame
    mask = L.structural_mask(layout, model.tokens_per_frame) if use_mask else None
    haptic = torch.zeros(N)
    haptic[torch.isin(L.token_frame_types(layout, 16), torch.tensor([L.OBS_PROPRIO, L.CONTACT]))] = 1.0
    key_bias = 2.5 * haptic[None].repeat(2, 1)                                  # (B, N)
    ref, _ = model(frames, tau, ft, text, mask)
    if use_mask:
        zero, _ = model(frames, tau, ft, text, mask, key_bias, torch.zeros(model.depth))
        assert torch.equal(zero, ref)
    else:  # without a mask the fused kernel may differ from the unmasked one in the last bit
        zero, _ = model(frames, tau, ft, text, mask, key_bias, torch.zeros(model.depth))
        torch.testing.assert_close(zero, ref, rtol=0, atol=1e-6)
    biased, _, attns = model(frames, tau, ft, text, mask, key_bias, torch.full((model.depth,), 1.0),
                             return_attn=True)
    assert (biased - ref).abs().max() > 1e-3
    _, _, attns0 = model(frames, tau, ft, text, mask, return_attn=True)
    hk = haptic.bool()
    for a, a0 in zip(attns, attns0):                                            # more mass on haptic keys
        assert float(a[..., hk].sum(-1).mean()) > float(a0[..., hk].sum(-1).mean()) + 0.05
    # only the blocks with a nonzero scale change: scale on block 0 alone differs from all blocks
    only0 = torch.zeros(model.depth)
    only0[0] = 1.0
    b0, _ = model(frames, tau, ft, text, mask, key_bias, only0)
    assert (b0 - ref).abs().max() > 1e-4 and (b0 - biased).abs().max() > 1e-4


def test_frame_times_match_between_teacher_student_and_pretraining():
    t_teacher = frame_times(L.Layout.teacher().frame_types_tensor())
    t_student = frame_times(L.Layout.student().frame_types_tensor())
    assert t_teacher.tolist()[4:] == t_student.tolist()[2:] == \
        [1.0, 2.0, 3.0, 1.0, 2.0, 3.0, pytest.approx(0.4), pytest.approx(0.8), pytest.approx(1.2), pytest.approx(1.6)]
    model = DiT(SMALL_TEST)
    pe_t = model.embed_positions(L.Layout.teacher().frame_types_tensor())
    pe_s = model.embed_positions(L.Layout.student().frame_types_tensor())
    assert torch.equal(pe_t[L.Layout.teacher().generated], pe_s[L.Layout.student().generated])
    assert torch.equal(pe_t[0], pe_s[0])


def test_tiny_parameter_count_and_sizes():
    counts = {k: sum(p.numel() for p in DiT(c).parameters()) for k, c in DIT_SIZES.items() if k != "base"}
    print("DiT parameters:", counts)
    assert 2_400_000 < counts["tiny"] < 2_800_000
    assert counts["tiny"] < counts["small"]
    assert (TINY.width, TINY.depth, TINY.heads, TINY.tokens_per_frame) == (128, 6, 4, 16)
    assert dit_config("tiny", depth=2).depth == 2
    with pytest.raises(ValueError, match="unknown DiT size"):
        dit_config("huge")
    with pytest.raises(ValueError, match="divisible"):
        DiTConfig(width=130, heads=4)


def test_bad_inputs_raise_with_names():
    model = DiT(SMALL_TEST)
    layout = L.Layout.student()
    frames, tau, ft, text = _inputs(layout)
    with pytest.raises(ValueError, match="tau must be"):
        model(frames, tau[:, :3], ft, text)
    with pytest.raises(ValueError, match="attn_mask"):
        model(frames, tau, ft, text, torch.ones(5, 5, dtype=torch.bool))
    with pytest.raises(ValueError, match="key_bias"):
        model(frames, tau, ft, text, None, torch.zeros(2, 7))
    with pytest.raises(ValueError, match="frames must be"):
        model(frames[:, :, :8], tau, ft, text)


def test_video_pretrain_loss_trains():
    torch.manual_seed(0)
    model = DiT(DiTConfig(width=64, depth=2, heads=4, text_dim=32))
    flow = RectifiedFlow()
    g = torch.Generator().manual_seed(0)
    latents = torch.randn(4, 4, 16, 8, 8, generator=g)
    text = torch.randn(4, 3, 32, generator=g)
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3)
    losses = []
    for step in range(40):
        loss, metrics = video_pretrain_loss(model, latents, text, flow,
                                            generator=torch.Generator().manual_seed(step % 4))
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(metrics["loss"])
    assert loss.dim() == 0 and set(metrics) == {"loss", "tau_mean"}
    # velocity target eps - x0 of unit Gaussians has variance 2: a zero predictor scores 2
    assert 1.6 < losses[0] < 2.4
    assert sum(losses[-4:]) / 4 < 0.75 * losses[0]
    with pytest.raises(ValueError, match="latent frames"):
        video_pretrain_loss(model, latents[:, :3], text, flow)


# --- the inference fast path (no autograd) ------------------------------------------------------

def _reference_forward(model, *args, **kw):
    """The training-path forward, evaluated without autograd (``fast_inference`` off)."""
    model.fast_inference = False
    try:
        with torch.no_grad():
            return model(*args, **kw)
    finally:
        model.fast_inference = True


def test_gelu_tanh_inference_is_torchs_tanh_gelu():
    from hapticwam.models.dit import gelu_tanh_inference
    x = torch.linspace(-8, 8, 4001) * torch.ones(3, 1)
    ref = torch.nn.functional.gelu(x, approximate="tanh")
    torch.testing.assert_close(gelu_tanh_inference(x.clone()), ref, atol=2e-6, rtol=1e-6)
    assert not torch.allclose(gelu_tanh_inference(x), torch.nn.functional.gelu(x), atol=1e-5)   # not erf-GELU


def test_fast_inference_matches_training_path_with_mask_and_key_bias():
    torch.manual_seed(0)
    model = _randomize_zero_init(DiT(SMALL_TEST)).eval()
    layout = L.Layout.student()
    frames, tau, ft, text = _inputs(layout, B=3)
    mask = L.structural_mask(layout, model.tokens_per_frame)
    kb = torch.randn(3, layout.n_frames * model.tokens_per_frame)
    scale = torch.tensor([0.5, -1.0, 2.0])
    frames_before = frames.clone()
    ref_v, ref_h = _reference_forward(model, frames, tau, ft, text, mask, kb, scale)
    with torch.no_grad():
        v, h = model(frames, tau, ft, text, mask, kb, scale)
        assert torch.equal(frames, frames_before)                       # inputs are not written
        torch.testing.assert_close(v, ref_v, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(h, ref_h, atol=1e-5, rtol=1e-5)
        # the reused biases follow an in-place change of the key bias (version counter) ...
        kb.mul_(-3.0)
        v2, _ = model(frames, tau, ft, text, mask, kb, scale)
        torch.testing.assert_close(v2, _reference_forward(model, frames, tau, ft, text, mask, kb, scale)[0],
                                   atol=1e-5, rtol=1e-5)
        assert not torch.allclose(v2, v, atol=1e-4)
        # ... and a new key-bias tensor, and no key bias at all
        v3, _ = model(frames, tau, ft, text, mask, torch.zeros_like(kb), scale)
        torch.testing.assert_close(v3, _reference_forward(model, frames, tau, ft, text, mask)[0], atol=1e-5, rtol=1e-5)
    # with autograd the training path runs and gradients flow
    frames.requires_grad_(True)
    v, _ = model(frames, tau, ft, text, mask, kb, scale)
    v.square().mean().backward()
    assert frames.grad is not None and frames.grad.abs().sum() > 0
