import pytest
import torch

from hapticwam.models.vae import CausalVideoVAE, VAEConfig, psnr

CFG = VAEConfig(base_channels=16)



def _vae(seed=0):
    torch.manual_seed(seed)
    return CausalVideoVAE(CFG).eval()


def _video(B, T, H=64, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(B, T, 3, H, H, generator=g) * 2 - 1


def _moving_squares(B, T, H=32, seed=0):
    """Synthetic clips: a coloured square moving over a smooth background."""
    g = torch.Generator().manual_seed(seed)
    yy, xx = torch.meshgrid(torch.arange(H), torch.arange(H), indexing="ij")
    out = torch.empty(B, T, 3, H, H)
    for b in range(B):
        col, bg = torch.rand(3, generator=g) * 2 - 1, torch.rand(3, generator=g) * 0.5 - 0.25
        x0, y0 = torch.randint(6, H - 6, (2,), generator=g)
        vx, vy = torch.randint(-2, 3, (2,), generator=g)
        for t in range(T):
            m = ((xx - x0 - vx * t).abs() < 5) & ((yy - y0 - vy * t).abs() < 5)
            out[b, t] = torch.where(m, col[:, None, None], bg[:, None, None] + 0.2 * torch.sin(xx / 5.0 + 0.3 * t))
    return out


@torch.no_grad()
def test_shapes_t1_and_t13():
    vae = _vae()
    for T, n in ((1, 1), (13, 4)):
        video = _video(2, T)
        mean, logvar = vae.encode(video)
        assert mean.shape == logvar.shape == (2, n, 16, 8, 8)
        assert vae.decode(mean).shape == (2, T, 3, 64, 64)
    assert vae.encode_image(_video(3, 1)[:, 0]).shape == (3, 16, 8, 8)
    assert vae.encode(_video(1, 5, H=32))[0].shape == (1, 2, 16, 4, 4)
    assert vae.decode(vae.encode(_video(1, 13))[0], n_frames=11).shape == (1, 11, 3, 64, 64)
    with pytest.raises(ValueError, match="1 \\+ 4k"):
        vae.encode(_video(1, 4))
    with pytest.raises(ValueError, match="decode to 13 frames"):
        vae.decode(torch.zeros(1, 4, 16, 8, 8), n_frames=5)


@torch.no_grad()
def test_encoder_and_decoder_are_causal():
    vae = _vae()
    video = _video(2, 13)
    mean, _ = vae.encode(video)
    changed = video.clone()
    changed[:, 12] = -changed[:, 12]                       # last frame (latent 3 covers frames 9..12)
    mean2, _ = vae.encode(changed)
    assert torch.equal(mean2[:, :3], mean[:, :3])          # latents 0, 1 (frames 1..4), 2 untouched
    assert (mean2[:, 3] - mean[:, 3]).abs().max() > 1e-2
    changed = video.clone()
    changed[:, 4] = -changed[:, 4]                         # last frame of latent 1
    mean3, _ = vae.encode(changed)
    assert torch.equal(mean3[:, 0], mean[:, 0])
    assert (mean3[:, 1] - mean[:, 1]).abs().max() > 1e-2
    # a single image is exactly the first causal latent
    torch.testing.assert_close(vae.encode_image(video[:, 0]), mean[:, 0], rtol=0, atol=1e-6)
    # decoder: frame 0 depends on latent 0 only; frames 1..4 do not depend on latents 2, 3
    out = vae.decode(mean)
    z = mean.clone()
    z[:, 2:] = torch.randn_like(z[:, 2:])
    out2 = vae.decode(z)
    assert torch.equal(out2[:, :5], out[:, :5])
    assert (out2[:, 5:] - out[:, 5:]).abs().max() > 1e-3


def test_psnr_values():
    a = torch.zeros(2, 3, 8, 8)
    assert float(psnr(a, a + 0.02)) == pytest.approx(10 * torch.log10(torch.tensor(4 / 4e-4)).item(), abs=1e-3)
    assert float(psnr(a, a + 2.0)) == pytest.approx(10 * torch.log10(torch.tensor(4.0)).item(), abs=1e-4)


def test_loss_metrics_and_latent_stats():
    vae = _vae()
    video = _video(2, 5, H=32)
    loss, metrics = vae.loss(video, generator=torch.Generator().manual_seed(0))
    assert set(metrics) == {"loss", "rec", "kl", "psnr"}
    assert metrics["kl"] >= 0 and loss.item() == pytest.approx(metrics["rec"] + CFG.kl_weight * metrics["kl"], rel=1e-5)
    loss.backward()
    assert all(p.grad is not None for p in vae.parameters())
    with torch.no_grad():
        raw, _ = vae.encode(video)                          # identity normalisation before fitting
        rec_raw = vae.decode(raw)
        shift, scale = vae.fit_latent_stats(video)
        z, _ = vae.encode(video)
        per_c = z.transpose(0, 2).flatten(1)
        torch.testing.assert_close(per_c.mean(1), torch.zeros(16), rtol=0, atol=1e-4)
        torch.testing.assert_close(per_c.std(1), torch.ones(16), rtol=0, atol=1e-4)
        torch.testing.assert_close(vae.decode(z), rec_raw, rtol=0, atol=1e-5)   # normalisation round-trips
        assert {"shift", "scale"} <= set(vae.state_dict())


def test_short_overfit_raises_psnr():
    torch.manual_seed(0)
    vae = CausalVideoVAE(CFG)
    video = _moving_squares(2, 5, H=32)
    with torch.no_grad():
        before = float(psnr(vae.decode(vae.encode(video)[0]), video))
    opt = torch.optim.Adam(vae.parameters(), lr=3e-3)
    for step in range(60):
        loss, metrics = vae.loss(video, generator=torch.Generator().manual_seed(step))
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        after = float(psnr(vae.decode(vae.encode(video)[0]), video))
    print(f"VAE overfit PSNR {before:.2f} dB -> {after:.2f} dB")
    assert after > before + 8.0
    assert after > 20.0
