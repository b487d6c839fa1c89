"""HHT encoders: shapes, FiLM identity at init, wrench causality, gradient flow."""
import pytest
import torch

from hapticwam.models.hht import (GelFusion, HapticTokenizer, HHTNorm, MechanicsEncoder,
                                  ProprioEncoder, WrenchEncoder)

B = 2
SMALL = {"hidden": 32, "wrench_dim": 16, "mech_width": 16}   # small widths keep the tests fast


def inputs(seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    kappa = torch.randn(B, 2, 11, generator=g)
    kappa[0, 1, 7:9] = float("nan")
    return {
        "rgb0_latent": torch.randn(B, 16, 8, 8, generator=g),
        "robot_state": torch.randn(B, 16, generator=g),
        "wrench_hist": torch.randn(B, 32, 6, generator=g) * 5,
        "prev_chunk": torch.randn(B, 16, 7, generator=g) * 0.01,
        "gel_latents": torch.randn(B, 2, 16, 8, 8, generator=g),
        "fields": torch.randn(B, 2, 8, 36, 48, generator=g) * 0.1,
        "contact_state": kappa,
    }


def test_shapes():
    torch.manual_seed(0)
    x = inputs()
    out = HapticTokenizer(**SMALL)(**x)
    for frame in (out.rgb0, out.gel, out.mech, out.proprio):
        assert frame.shape == (B, 16, 8, 8) and torch.isfinite(frame).all()
    assert out.wrench_vec.shape == (B, 16)
    assert out.obs_frames().shape == (B, 4, 16, 8, 8)
    assert torch.equal(out.obs_frames()[:, 0], x["rgb0_latent"])
    student = HapticTokenizer(tactile=False, **SMALL)
    s_out = student(x["rgb0_latent"], x["robot_state"], x["wrench_hist"], x["prev_chunk"])
    assert s_out.gel is None and s_out.mech is None and s_out.obs_frames().shape == (B, 2, 16, 8, 8)
    assert not any(n.startswith(("gel", "mech")) for n, _ in student.named_parameters())
    feats, pooled = WrenchEncoder(dim=32)(x["wrench_hist"])
    assert feats.shape == (B, 32, 32) and pooled.shape == (B, 32)
    torch.testing.assert_close(pooled, feats.mean(1))
    with pytest.raises(ValueError, match="gel_latents"):
        HapticTokenizer(**SMALL)(x["rgb0_latent"], x["robot_state"], x["wrench_hist"], x["prev_chunk"])


def test_gel_fusion_starts_as_finger_mean():
    gel = torch.randn(B, 2, 16, 8, 8)
    torch.testing.assert_close(GelFusion()(gel), gel.mean(1), rtol=0, atol=1e-6)


def test_film_is_identity_at_init():
    torch.manual_seed(0)
    enc = MechanicsEncoder(width=16)
    x = inputs()
    ex = enc.encode_x(x["fields"])
    for kappa in (x["contact_state"], torch.zeros(B, 2, 11), 100 * torch.randn(B, 2, 11)):
        assert torch.equal(enc.encode_fingers(x["fields"], kappa), ex)
    # once the last FiLM layer is non-zero, the contact state modulates the encoding
    with torch.no_grad():
        enc.film[-1].weight.normal_()
    assert not torch.allclose(enc.encode_fingers(x["fields"], x["contact_state"]), ex)


def test_kappa_features_replace_nan_cop_with_zero_and_flag():
    enc = MechanicsEncoder()
    kappa = torch.ones(2, 11)
    kappa[1, 7:9] = float("nan")
    feats = enc.kappa_features(kappa)
    assert feats.shape == (2, 12) and torch.isfinite(feats).all()
    assert torch.equal(feats[:, 11], torch.tensor([1.0, 0.0]))
    assert torch.equal(feats[1, 7:9], torch.zeros(2))
    torch.testing.assert_close(feats[0, :11], 1.0 / enc.state_scale)


def test_wrench_conv_is_causal():
    torch.manual_seed(0)
    enc = WrenchEncoder(dim=16)
    w = torch.randn(2, 32, 6)
    feats, _ = enc(w)
    for k in (31, 20, 5):
        w2 = w.clone()
        w2[:, k] += 3.0
        feats2, _ = enc(w2)
        assert torch.equal(feats2[:, :k], feats[:, :k])
        assert (feats2[:, k] - feats[:, k]).abs().max() > 1e-4
    # the receptive field of the last tick spans 31 ticks: tick 1 reaches it, tick 0 does not
    w3 = w.clone()
    w3[:, 0] += 3.0
    assert torch.equal(enc(w3)[0][:, 31], feats[:, 31])
    w4 = w.clone()
    w4[:, 1] += 3.0
    assert not torch.equal(enc(w4)[0][:, 31], feats[:, 31])


def test_gradients_reach_every_trainable_parameter():
    torch.manual_seed(0)
    model = HapticTokenizer(**SMALL)
    x = inputs()

    def grads() -> dict:
        model.zero_grad()
        out = model(**x)
        (out.gel.square().mean() + out.mech.square().mean() + out.proprio.square().mean()
         + out.wrench_vec.square().mean()).backward()
        return {n: p.grad for n, p in model.named_parameters()}

    g = grads()
    assert all(v is not None and torch.isfinite(v).all() for v in g.values())
    # zero-initialised FiLM output layer: its input layer gets exactly zero gradient at init
    blocked = {"mech.film.0.weight", "mech.film.0.bias"}
    for name, v in g.items():
        assert (v.abs().sum() == 0) == (name in blocked), name
    with torch.no_grad():
        model.mech.film[-1].weight.normal_(std=0.1)
    assert all(v.abs().sum() > 0 for v in grads().values())


def test_norm_round_trip_fit_and_validation():
    n = HHTNorm()
    assert HHTNorm.from_dict(n.to_dict()) == n
    with pytest.raises(ValueError, match="mech_scale"):
        HHTNorm(mech_scale=(1.0,) * 7)
    with pytest.raises(ValueError, match="wrench_scale"):
        HHTNorm(wrench_scale=(1.0, 1.0, 1.0, 1.0, 1.0, 0.0))
    with pytest.raises(ValueError, match="unknown keys"):
        HHTNorm.from_dict({"nope": [1.0]})
    g = torch.Generator().manual_seed(0)
    batch = {"robot_state": torch.randn(64, 16, generator=g) * 2 + 1,
             "wrench_hist": torch.randn(64, 32, 6, generator=g) * 4,
             "prev_chunk": torch.randn(64, 16, 7, generator=g) * 0.01,
             "fields": torch.randn(64, 2, 8, 9, 12, generator=g) * 0.3,
             "contact_state": torch.randn(64, 2, 11, generator=g),
             "has_tactile": torch.ones(64)}
    fit = HHTNorm.fit(batch)
    assert all(abs(s - 4) < 0.2 for s in fit.wrench_scale)
    assert all(abs(s - 0.3) < 0.01 for s in fit.mech_scale)
    assert all(abs(o - 1) < 1.0 for o in fit.robot_offset)
    assert HHTNorm.from_dict(fit.to_dict()) == fit
    # a ProprioEncoder built on the fitted norm sees unit-scale wrenches
    enc = ProprioEncoder(fit, hidden=16, wrench_dim=8)
    torch.testing.assert_close(enc.wrench.scale, torch.tensor(fit.wrench_scale, dtype=torch.float32))


def test_fit_floors_constant_channels():
    """A channel constant in the demonstrations gets its physical floor, not 1e-6."""
    from hapticwam.models.hht import SCALE_FLOORS
    g = torch.Generator().manual_seed(0)
    b = {"robot_state": torch.randn(32, 16, generator=g), "wrench_hist": torch.randn(32, 8, 6, generator=g),
         "prev_chunk": torch.randn(32, 16, 7, generator=g) * 0.01}
    b["robot_state"][:, 4] = 0.3          # a rotation-matrix term the expert never changes
    b["prev_chunk"][..., 3:5] = 0.0       # rotation deltas it never uses
    n = HHTNorm.fit(b)
    assert n.robot_scale[4] == pytest.approx(SCALE_FLOORS["robot_scale"][4])
    assert n.action_scale[3] == pytest.approx(1e-2) and n.action_scale[4] == pytest.approx(1e-2)
    # a 1e-4 rad deviation of the policy's own rows stays a fraction of a sigma
    assert 1e-4 / n.action_scale[3] < 0.05
    assert n.robot_scale[0] == pytest.approx(float(b["robot_state"][:, 0].double().std()), rel=1e-6)
