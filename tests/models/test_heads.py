"""Contact heads and losses: hand computations, stop-gradient, ν = 0, masking."""
import math

import torch
import torch.nn.functional as F

from hapticwam.models.contact_codec import ContactCodec, split_groups
from hapticwam.models.heads import (ContactHeads, band_loss, event_loss, group_residuals,
                                    heteroscedastic_contact_loss, hid_step_weights,
                                    uncertainty_reg)

SIZES = (4, 2, 2, 2, 2, 3, 1)   # a small example: values per group


def small_groups(seed: int, B: int = 2, J: int = 3):
    g = torch.Generator().manual_seed(seed)
    hat = [torch.randn(B, J, n, generator=g) for n in SIZES]
    ref = [torch.randn(B, J, n, generator=g) for n in SIZES]
    log_sigma = torch.randn(B, J, 7, generator=g) * 0.5
    return hat, ref, log_sigma


def test_heads_shapes_and_zero_init_uncertainty():
    torch.manual_seed(0)
    heads = ContactHeads(width=24, hidden=16)
    h = torch.randn(2, 3, 5, 24)
    logits, log_sigma = heads(h)
    assert logits.shape == (2, 3, 5) and log_sigma.shape == (2, 3, 7)
    assert torch.equal(log_sigma, torch.zeros(2, 3, 7))
    assert logits.abs().sum() > 0
    # heads pool over tokens: permuting the T tokens changes nothing
    perm = h[:, :, torch.randperm(5)]
    torch.testing.assert_close(heads(perm)[0], logits)


def test_loss_matches_hand_computation():
    # one sample, one step; group m has residual d_m, σ_m = exp(s_m)
    hat = [torch.tensor([[[1.0, 2.0, 0.0, 0.0]]]), torch.tensor([[[1.0, 1.0]]]),
           torch.zeros(1, 1, 2), torch.zeros(1, 1, 2), torch.zeros(1, 1, 2),
           torch.tensor([[[0.5, 0.5, 0.5]]]), torch.tensor([[[3.0]]])]
    ref = [torch.zeros(1, 1, 4), torch.zeros(1, 1, 2), torch.zeros(1, 1, 2), torch.ones(1, 1, 2),
           torch.zeros(1, 1, 2), torch.zeros(1, 1, 3), torch.tensor([[[1.0]]])]
    d = [5.0, 2.0, 0.0, 2.0, 0.0, 0.75, 4.0]
    s = [0.0, 0.5, -0.5, 1.0, 0.0, -1.0, 0.25]
    log_sigma = torch.tensor(s).reshape(1, 1, 7)
    torch.testing.assert_close(group_residuals(hat, ref), torch.tensor(d).reshape(1, 1, 7))
    expected = sum((dm * math.exp(-2 * sm) + 2 * sm) * math.exp(2 * sm) ** 0.5 for dm, sm in zip(d, s))
    loss = heteroscedastic_contact_loss(hat, ref, log_sigma, nu=0.5)
    assert abs(float(loss) - expected) < 1e-5
    # normalize=True divides each d_m by the group size
    expected_n = sum((dm / n * math.exp(-2 * sm) + 2 * sm) * math.exp(sm) for dm, sm, n in zip(d, s, SIZES))
    assert abs(float(heteroscedastic_contact_loss(hat, ref, log_sigma, normalize=True)) - expected_n) < 1e-5


def test_packed_frames_are_split_by_the_codec_groups():
    g = torch.Generator().manual_seed(0)
    a, b = torch.randn(2, 3, 16, 8, 8, generator=g), torch.randn(2, 3, 16, 8, 8, generator=g)
    log_sigma = torch.randn(2, 3, 7, generator=g)
    from_frames = heteroscedastic_contact_loss(a, b, log_sigma)
    from_groups = heteroscedastic_contact_loss(split_groups(a), split_groups(b), log_sigma)
    assert torch.equal(from_frames, from_groups)
    d = group_residuals(a, b)
    assert torch.allclose(d[..., 0], ((a - b)[:, :, 0:4] ** 2).sum((-3, -2, -1)))
    assert torch.allclose(d[..., 6], ((a - b)[:, :, 15] ** 2).sum((-2, -1)))
    # the event channel is in no contact group
    c = a.clone()
    c[:, :, 12] += 1.0
    assert torch.equal(group_residuals(c, b), d)


def test_stop_gradient_matches_analytic_derivative():
    hat, ref, s = small_groups(1)
    s = s.clone().requires_grad_(True)
    nu = 0.5
    loss = heteroscedastic_contact_loss(hat, ref, s, nu=nu)
    loss.backward()
    d = group_residuals(hat, ref)
    n_pairs = d.shape[0] * d.shape[1]
    sd = s.detach()
    # with sg: dL/ds = (-2 d e^{-2s} + 2) e^{2 ν s}; without sg there would be an extra
    # 2ν (d e^{-2s} + 2s) e^{2νs} term
    analytic = (-2 * d * torch.exp(-2 * sd) + 2) * torch.exp(2 * nu * sd) / n_pairs
    torch.testing.assert_close(s.grad, analytic, rtol=1e-5, atol=1e-6)
    no_sg = analytic + 2 * nu * (d * torch.exp(-2 * sd) + 2 * sd) * torch.exp(2 * nu * sd) / n_pairs
    assert (s.grad - no_sg).abs().max() > 1e-2
    # the residual gradient is scaled by σ^{-2} sg[σ^2]^ν
    hat0 = [h.clone().requires_grad_(True) for h in hat]
    heteroscedastic_contact_loss(hat0, ref, sd, nu=nu).backward()
    w = torch.exp(-2 * sd) * torch.exp(2 * nu * sd) / n_pairs                     # (B, J, 7)
    torch.testing.assert_close(hat0[6].grad, 2 * (hat[6] - ref[6]) * w[..., 6:7])


def test_nu_zero_is_the_standard_heteroscedastic_loss():
    hat, ref, s = small_groups(2)
    d = group_residuals(hat, ref)
    standard = (d / torch.exp(2 * s) + torch.log(torch.exp(2 * s))).sum(-1).mean()
    torch.testing.assert_close(heteroscedastic_contact_loss(hat, ref, s, nu=0.0), standard)
    # ν = 1 weights every group by σ^2: (d + σ^2 log σ^2)
    nu1 = (d + torch.exp(2 * s) * 2 * s).sum(-1).mean()
    torch.testing.assert_close(heteroscedastic_contact_loss(hat, ref, s, nu=1.0), nu1)


def test_masked_samples_contribute_zero():
    hat, ref, s = small_groups(3, B=3)
    valid = torch.tensor([1.0, 0.0, 1.0])
    loss = heteroscedastic_contact_loss(hat, ref, s, valid_mask=valid)
    keep = [0, 2]
    sub = heteroscedastic_contact_loss([h[keep] for h in hat], [r[keep] for r in ref], s[keep])
    torch.testing.assert_close(loss, sub)
    # garbage (even NaN) in the masked sample changes neither value nor the valid gradients
    hat2 = [h.clone() for h in hat]
    hat2[0][1] = float("nan")
    hat2 = [h.requires_grad_(True) for h in hat2]
    s2 = s.clone().requires_grad_(True)
    loss2 = heteroscedastic_contact_loss(hat2, ref, s2, valid_mask=valid)
    torch.testing.assert_close(loss2, loss)
    loss2.backward()
    assert torch.equal(s2.grad[1], torch.zeros(3, 7)) and torch.isfinite(s2.grad).all()
    assert all(torch.equal(h.grad[1], torch.zeros_like(h.grad[1])) for h in hat2)
    assert all(torch.isfinite(h.grad).all() for h in hat2)
    # per-(sample, step) masks; all masked -> 0
    pair = torch.ones(3, 3)
    pair[0, 2] = 0
    assert torch.isfinite(heteroscedastic_contact_loss(hat, ref, s, valid_mask=pair))
    assert float(heteroscedastic_contact_loss(hat, ref, s, valid_mask=torch.zeros(3))) == 0.0
    logits = torch.randn(3, 3, 5)
    ev = torch.randint(0, 5, (3, 3))
    torch.testing.assert_close(event_loss(logits, ev, valid), event_loss(logits[keep], ev[keep]))
    bad = logits.clone()
    bad[1] = float("nan")
    bad.requires_grad_(True)
    event_loss(bad, ev, valid).backward()
    assert torch.equal(bad.grad[1], torch.zeros(3, 5)) and torch.isfinite(bad.grad).all()
    frames = torch.randn(3, 3, 16, 8, 8)
    torch.testing.assert_close(band_loss(frames, ev, valid), band_loss(frames[keep], ev[keep]))
    torch.testing.assert_close(uncertainty_reg(s, valid), uncertainty_reg(s[keep]))


def test_event_band_and_uncertainty_terms():
    g = torch.Generator().manual_seed(4)
    logits = torch.randn(2, 3, 5, generator=g)
    ev = torch.tensor([[0, 1, 2], [3, 4, 0]])
    torch.testing.assert_close(event_loss(logits, ev), F.cross_entropy(logits.reshape(6, 5), ev.reshape(6)))
    codec = ContactCodec()
    frames = torch.zeros(2, 3, 16, 8, 8)
    frames[:, :, 12] = codec.pack_events(ev)
    assert float(band_loss(frames, ev)) == 0.0
    # predicting "none" everywhere for a true "slip": 12 cells wrong by 1 on each side of 64
    wrong = torch.zeros(1, 1, 16, 8, 8)
    wrong[:, :, 12] = codec.pack_events(torch.tensor([[0]]))
    assert abs(float(band_loss(wrong, torch.tensor([[3]]))) - 24 / 64) < 1e-7
    s = torch.tensor([[[1.0, -2.0, 0.0, 0.0, 0.5, 0.0, 0.0]]])
    assert abs(float(uncertainty_reg(s)) - 5.25) < 1e-6


def test_hid_step_weights():
    probs = torch.tensor([[[0.5, 0.5, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0, 0.0]]])
    logits = torch.log(probs.clamp(min=1e-30))                            # p[none] = 0.5, 1.0
    log_sigma = torch.log(torch.tensor([[[1.0] * 7, [0.5] * 7]]))
    w = hid_step_weights(logits, log_sigma, eta=4.0, rho=1.0)
    torch.testing.assert_close(w, torch.tensor([[3.0 * math.exp(-1.0), math.exp(-0.5)]]))
