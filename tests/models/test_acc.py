"""ACC: key bias placement and value, student gate, μ init, loss, package summaries."""
import math

import pytest
import torch
import torch.nn.functional as F

from hapticwam.models.acc import (ACC, acc_loss, mean_abs_field_change, noisy_package_summary,
                                  package_summary)
from hapticwam.models.contact_codec import SUMMARY_DIM, ContactCodec

B, T, DEPTH, VIS, WD = 3, 4, 5, 12, 8
# haptic frames by hand from the layout docstring: teacher gel (1), mech (2), contact (7, 8, 9);
# student proprio (1), contact (5, 6, 7)
HAPTIC = {True: [1, 2, 7, 8, 9], False: [1, 5, 6, 7]}
N_FRAMES = {True: 14, False: 12}


def make(tactile: bool, seed: int = 0):
    torch.manual_seed(seed)
    acc = ACC(tokens_per_frame=T, depth=DEPTH, vis_dim=VIS, wrench_dim=WD, hidden=16, tactile=tactile)
    g = torch.Generator().manual_seed(seed + 1)
    args = dict(wrench_vec=torch.randn(B, WD, generator=g),
                tokens=torch.randn(B, N_FRAMES[tactile] * T, VIS, generator=g),
                prev_chunk=torch.randn(B, 16, 7, generator=g) * 0.01,
                prev_summary=torch.randn(B, SUMMARY_DIM, generator=g),
                tactile_change=torch.rand(B, 16, generator=g) if tactile else None)
    return acc, args


@pytest.mark.parametrize("tactile", [True, False])
def test_key_bias_on_haptic_tokens_only(tactile):
    acc, args = make(tactile)
    with torch.no_grad():
        acc.zeta.copy_(torch.tensor([-1.0, 0.0, 0.5, 1.0, 2.0]))
    out = acc(**args)
    N = N_FRAMES[tactile] * T
    assert out.key_bias.shape == (B, N)
    frame_of_token = torch.arange(N) // T
    haptic = torch.isin(frame_of_token, torch.tensor(HAPTIC[tactile]))
    assert torch.equal(out.key_bias[:, ~haptic], torch.zeros(B, int((~haptic).sum())))
    b = (out.p_evt * F.softplus(acc.zeta)).sum(-1)                       # b(p) by hand
    expected = (b * out.gate)[:, None].expand(B, int(haptic.sum()))
    torch.testing.assert_close(out.key_bias[:, haptic], expected)
    assert (out.key_bias[:, haptic] > 0).all()
    torch.testing.assert_close(out.p_evt, out.event_logits.softmax(-1))


def test_student_gate_is_the_anticipatory_gate():
    acc, args = make(tactile=False)
    out = acc(**args)
    assert torch.equal(out.gate, out.g_ant)
    assert torch.equal(out.alpha, torch.ones(B)) and out.g_react is None
    assert acc.w_alpha is None and acc.react is None


def test_teacher_gate_blends_anticipatory_and_reactive():
    acc, args = make(tactile=True)
    out = acc(**args)
    torch.testing.assert_close(out.gate, out.alpha * out.g_ant + (1 - out.alpha) * out.g_react)
    assert ((out.alpha > 0) & (out.alpha < 1)).all()
    # the reactive gate depends on the tactile change only
    args2 = dict(args, tactile_change=args["tactile_change"] + 1.0)
    out2 = acc(**args2)
    assert torch.equal(out2.g_ant, out.g_ant) and not torch.equal(out2.g_react, out.g_react)
    with pytest.raises(ValueError, match="tactile_change"):
        acc(**dict(args, tactile_change=None))


def test_mu_starts_at_zero_and_zeta_gives_ln2():
    for tactile in (True, False):
        acc, args = make(tactile)
        out = acc(**args)
        assert out.key_bias_scale is acc.mu and torch.equal(acc.mu.detach(), torch.zeros(DEPTH))
        torch.testing.assert_close(acc.event_weight(out.p_evt), torch.full((B,), math.log(2.0)))
        # the backbone's score update is exactly zero at init
        scores = torch.randn(B, 2, out.key_bias.shape[1], out.key_bias.shape[1])
        for layer in range(DEPTH):
            biased = scores + out.key_bias_scale[layer] * out.key_bias[:, None, None, :]
            assert torch.equal(biased, scores)


def test_visual_summary_pools_the_right_frames():
    for tactile, frames in ((False, [0]), (True, [0, 1, 2])):
        acc, args = make(tactile)
        base = acc(**args).g_ant
        tokens = args["tokens"].clone()
        others = [f for f in range(N_FRAMES[tactile]) if f not in frames]
        for f in others:
            tokens[:, f * T:(f + 1) * T] = 100.0
        assert torch.equal(acc(**dict(args, tokens=tokens)).g_ant, base)
        for f in frames:
            tokens = args["tokens"].clone()
            tokens[:, f * T:(f + 1) * T] += 3.0 * torch.randn(B, T, VIS)
            assert not torch.equal(acc(**dict(args, tokens=tokens)).g_ant, base)
    acc, args = make(False)
    with pytest.raises(ValueError, match="tokens"):
        acc(**dict(args, tokens=args["tokens"][:, :-1]))


def test_gradients_reach_acc_parameters():
    acc, args = make(tactile=True)

    def grads() -> dict:
        acc.zero_grad()
        out = acc(**args)
        # a stand-in backbone term: the biased scores of every block feed the loss
        backbone = (out.key_bias_scale[:, None, None] * out.key_bias[None]).square().sum()
        (acc_loss(out, torch.tensor([1.0, 0.0, 1.0]), torch.tensor([2, 0, 3])) + backbone
         + out.key_bias_scale.sum()).backward()
        return {n: p.grad for n, p in acc.named_parameters()}

    # μ = 0: ζ learns only once the backbone uses the bias; everything else learns at once
    for name, g in grads().items():
        assert g is not None and (g.abs().sum() > 0) == (name != "zeta"), name
    with torch.no_grad():
        acc.mu.fill_(0.1)
    assert all(g.abs().sum() > 0 for g in grads().values())


def test_acc_loss_matches_hand_computation():
    acc, args = make(tactile=True)
    out = acc(**args)
    y = torch.tensor([1.0, 0.0, 1.0])
    e = torch.tensor([2, 0, 4])
    g = out.gate.detach()
    logp = out.event_logits.detach().log_softmax(-1)
    bce = -sum(math.log(g[i]) if y[i] else math.log(1 - g[i]) for i in range(B)) / B
    ce = -sum(float(logp[i, e[i]]) for i in range(B)) / B
    loss = acc_loss(out, y, e, lambda_g=0.2, lambda_e=0.5).item()
    assert abs(loss - (0.2 * bce + 0.5 * ce)) < 1e-5
    assert abs(acc_loss(out, y, e, lambda_g=1.0, lambda_e=0.0).item() - bce) < 1e-5


def test_tactile_change_and_package_summaries():
    f = torch.zeros(2, 2, 8, 4, 4)
    fp = torch.zeros(2, 2, 8, 4, 4)
    f[0, 1, 3, :2] = 0.4                                               # half the taxels move 0.4
    fp[1, 0, 0] = float("nan")
    ch = mean_abs_field_change(f, fp, mech_scale=(1.0, 1.0, 1.0, 0.1, 1.0, 1.0, 1.0, 1.0))
    assert ch.shape == (2, 16) and torch.isfinite(ch).all()
    assert abs(float(ch[0, 8 + 3]) - 2.0) < 1e-6 and float(ch.sum()) == pytest.approx(2.0)
    codec = ContactCodec()
    frames = torch.randn(B, 3, 16, 8, 8)
    summ = package_summary(frames, codec, step=1)
    torch.testing.assert_close(summ, codec.summarize(frames[:, 1]))
    clean = package_summary(frames, codec)
    torch.testing.assert_close(noisy_package_summary(frames, codec, tau_max=0.0), clean)
    a = noisy_package_summary(frames, codec, generator=torch.Generator().manual_seed(0))
    b = noisy_package_summary(frames, codec, generator=torch.Generator().manual_seed(0))
    assert torch.equal(a, b) and a.shape == (B, SUMMARY_DIM) and not a.requires_grad
    assert not torch.allclose(a, package_summary(frames, codec))
    with pytest.raises(ValueError, match="tau_max"):
        noisy_package_summary(frames, codec, tau_max=1.5)
