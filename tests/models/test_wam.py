"""HapticWAM composition: loss terms, gradient routing, ACC at μ = 0, student isolation, masks,
sampling shapes and ablations, teacher -> student initialisation, checkpoint round trip."""
import dataclasses
import math

import numpy as np
import pytest
import torch

from hapticwam.configs import ModelConfig
from hapticwam.data import schema
from hapticwam.data.episode import Episode
from hapticwam.data.synthetic import synthetic_episode
from hapticwam.data.windows import collate, make_window
from hapticwam.configs import WindowConfig
from hapticwam.models.contact_codec import SUMMARY_DIM
from hapticwam.models.dit import DiT, DiTConfig, perturb_zero_init
from hapticwam.models.lora import LoRALinear
from hapticwam.models.vae import CausalVideoVAE, VAEConfig
from hapticwam.models.backbone import save_backbone
from hapticwam.models.wam import HapticWAM, load_wam, load_backbone, student_from_teacher
from hapticwam.models.wam_loss import LOSS_TERMS
from hapticwam.models.wam_obs import obs_to_batch
from hapticwam.checkpoint import save_checkpoint

CFG = ModelConfig(text_dim=32, hht_width=16, acc_hidden=16, lora_rank=4, lora_alpha=4.0)
GRID = (12, 9)     # small tactile grid (W, H): resized to 36 x 48 inside the model



def tiny_backbone(seed: int = 0):
    """A tiny VAE + DiT whose adaLN-Zero / final layers are randomised (as after pretraining)."""
    torch.manual_seed(seed)
    dit = DiT(DiTConfig(width=32, depth=2, heads=2, text_dim=32))
    perturb_zero_init(dit, torch.Generator().manual_seed(seed + 1), std=0.05)
    return CausalVideoVAE(VAEConfig(base_channels=8)), dit


@pytest.fixture(scope="module")
def backbone():
    return tiny_backbone()


@pytest.fixture(scope="module")
def batch():
    wc = WindowConfig()
    nom = Episode(*synthetic_episode("waffles", 0, "nominal", tactile_grid=GRID), None)
    fail = Episode(*synthetic_episode("carton", 1, "failure", tactile_grid=GRID), None)
    return collate([make_window(nom, 1.0, wc), make_window(nom, 2.8, wc),
                    make_window(fail, 2.5, wc), make_window(fail, 3.5, wc)])


def teacher(backbone, seed=0):
    torch.manual_seed(seed)
    return HapticWAM(CFG, student=False, vae=backbone[0], dit=backbone[1])


def gen(seed=0):
    return torch.Generator().manual_seed(seed)


def copy_batch(batch, **changes):
    out = {k: (v.copy() if isinstance(v, np.ndarray) else list(v) if isinstance(v, list) else v)
           for k, v in batch.items()}
    out.update(changes)
    return out


def test_loss_is_finite_and_every_term_reported(backbone, batch):
    model = teacher(backbone)
    loss, m = model(batch, generator=gen())
    assert torch.isfinite(loss)
    assert set(LOSS_TERMS) | {"loss"} <= set(m)
    assert all(isinstance(v, float) and math.isfinite(v) for v in m.values())
    c = CFG
    total = (c.lambda_a * m["l_act"] + c.lambda_v * m["l_vid"] + c.lambda_c * m["l_con"] + c.lambda_w * m["l_w"]
             + c.lambda_e * (m["l_evt"] + m["l_band"]) + m["l_acc"] + c.lambda_sigma * m["l_sigma"])
    assert m["loss"] == pytest.approx(total, rel=1e-5)
    assert m["l_act"] > 0 and m["l_con"] > 0 and m["l_acc"] > 0
    loss2, m2 = model(batch, generator=gen())                       # deterministic given the generator
    assert m2 == m


def test_backward_reaches_trainable_modules_not_frozen_ones(backbone, batch):
    model = teacher(backbone)
    loss, _ = model(batch, generator=gen())
    loss.backward()
    named = dict(model.named_parameters())
    trainable = {k for k, p in named.items() if p.requires_grad}
    assert all(named[k].grad is not None for k in trainable)
    for prefix in ("backbone.", "hht.gel.", "hht.mech.enc.", "hht.mech.film.", "hht.proprio.",
                   "acc.phi.", "acc.react.", "acc.w_alpha.", "acc.mu", "heads.event.", "heads.sigma."):
        grads = [named[k].grad.abs().sum() for k in trainable if k.startswith(prefix)]
        assert grads and sum(grads) > 0, prefix
    # the backbone trains its LoRA factors and the frame-type embeddings (types it never saw), nothing else
    own = ("lora_A", "lora_B", "type_embed.weight")
    lora = [k for k in trainable if k.startswith("backbone.")]
    assert lora and all(k.endswith(own) for k in lora) and "backbone.type_embed.weight" in lora
    for k, p in named.items():
        if k.startswith(("vae.", "backbone.")) and not k.endswith(own):
            assert not p.requires_grad and p.grad is None, k
    assert not list(model.text.parameters())


def test_zero_mu_equals_no_acc_bias_exactly(backbone, batch):
    model = teacher(backbone)
    with torch.no_grad():
        model.acc.zeta.copy_(torch.tensor([0.5, 1.0, 2.0, -1.0, 0.3]))
        b = {k: torch.as_tensor(v) if isinstance(v, np.ndarray) else v for k, v in batch.items()}
        obs = model.encode_observation(b)
        acc = model.run_acc(obs, torch.randn(4, SUMMARY_DIM, generator=gen(3)))
        assert torch.equal(model.acc.mu, torch.zeros_like(model.acc.mu))
        assert acc.key_bias.abs().sum() > 0
        x = torch.randn(4, 10, 16, 8, 8, generator=gen(4))
        tau = torch.tensor([0.2, 0.5, 0.7, 0.9])
        v_acc, h_acc = model.denoise(obs, x, tau, acc)
        v_off, h_off = model.denoise(obs, x, tau, None)
        assert torch.equal(v_acc, v_off) and torch.equal(h_acc, h_off)
        model.acc.mu.fill_(0.5)
        v_on, _ = model.denoise(obs, x, tau, model.run_acc(obs, torch.zeros(4, SUMMARY_DIM)))
        assert not torch.allclose(v_on, v_off)


def test_student_has_no_tactile_parameters_and_ignores_tactile_inputs(backbone, batch):
    student = student_from_teacher(teacher(backbone))
    names = [k for k, _ in student.named_parameters()]
    assert student.hht.gel is None and student.hht.mech is None
    assert student.acc.react is None and student.acc.w_alpha is None
    assert not any(k.startswith(("hht.gel", "hht.mech", "acc.react", "acc.w_alpha")) for k in names)
    rng = np.random.default_rng(0)
    altered = copy_batch(batch,
                         gel=rng.integers(0, 255, batch["gel"].shape).astype(np.uint8),
                         fields=rng.normal(size=batch["fields"].shape).astype(np.float32),
                         fields_prev=rng.normal(size=batch["fields_prev"].shape).astype(np.float32),
                         contact_state=rng.normal(size=batch["contact_state"].shape).astype(np.float32))
    _, m0 = student(batch, generator=gen())
    _, m1 = student(altered, generator=gen())
    assert m0 == m1
    s0 = student.sample(batch, n_candidates=2, n_steps=2, generator=gen(5))
    s1 = student.sample({k: v for k, v in altered.items() if k not in ("gel",)}, n_candidates=2, n_steps=2,
                        generator=gen(5))
    assert torch.equal(s0.actions, s1.actions) and torch.equal(s0.contact_frames, s1.contact_frames)
    assert torch.equal(s0.event_probs, s1.event_probs) and torch.equal(s0.gate, s1.gate)


def test_failed_demonstrations_contribute_nothing_to_action_loss(backbone, batch):
    model = teacher(backbone)
    _, m = model(copy_batch(batch, action_weight=np.zeros(4, np.float32)), generator=gen())
    assert m["l_act"] == 0.0 and m["l_con"] > 0
    w = np.array([1, 1, 0, 0], np.float32)                       # samples 2, 3 fail
    base = copy_batch(batch, action_weight=w)
    moved = copy_batch(base)
    moved["actions"][2:] += 0.05                                 # failed samples' actions change
    _, a = model(base, generator=gen())
    _, b = model(moved, generator=gen())
    assert a["l_act"] == pytest.approx(b["l_act"], rel=1e-6, abs=0)
    moved_ok = copy_batch(base)
    moved_ok["actions"][:2] += 0.05
    _, c = model(moved_ok, generator=gen())
    assert c["l_act"] != pytest.approx(a["l_act"], rel=1e-3)


def test_has_tactile_zero_masks_contact_terms(backbone, batch):
    model = teacher(backbone)
    off = copy_batch(batch, has_tactile=np.zeros(4, np.float32))
    loss, m = model(off, generator=gen())
    for k in ("l_con", "l_w", "l_evt", "l_band", "l_acc", "l_sigma"):
        assert m[k] == 0.0, k
    assert m["l_act"] > 0 and m["l_vid"] > 0
    garbage = copy_batch(off)
    for k in ("c_dD", "c_dFz", "c_mask", "c_slip", "c_wrench", "c_arm_wrench"):
        garbage[k] = np.full_like(garbage[k], np.nan)
    garbage["c_event"] = np.full_like(garbage["c_event"], 3)
    garbage["c_contact"] = np.ones_like(garbage["c_contact"])
    loss_g, m_g = model(garbage, generator=gen())
    assert m_g == m
    loss_g.backward()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)
    half = copy_batch(batch, has_tactile=np.array([1, 0, 1, 0], np.float32))
    _, m_h = model(half, generator=gen())
    assert m_h["l_con"] > 0 and m_h["l_acc"] > 0


@pytest.mark.parametrize("student", [False, True])
def test_sample_shapes_and_ablations(backbone, batch, student):
    model = teacher(backbone)
    model = student_from_teacher(model) if student else model
    obs = {k: batch[k] for k in ("rgb", "robot_state", "wrench_hist", "prev_chunk", "task_id", "gel", "fields",
                                 "fields_prev", "contact_state")}
    obs["rgb"] = obs["rgb"][:, 0]                                  # current frame only
    B, K = 4, 3
    out = model.sample(obs, n_candidates=K, n_steps=3, generator=gen(1))
    assert out.actions.shape == (B, K, 16, 7)
    assert out.event_probs.shape == (B, K, 3, 5) and out.log_sigma.shape == (B, K, 3, 7)
    assert out.contact_frames.shape == (B, K, 3, 16, 8, 8) and out.video.shape == (B, K, 3, 16, 8, 8)
    assert out.gate.shape == (B,) and out.p_evt.shape == (B, 5)
    assert out.package["c_cop"].shape == (B, K, 3, 2, 2) and out.package["c_event"].shape == (B, K, 3)
    torch.testing.assert_close(out.event_probs.sum(-1), torch.ones(B, K, 3))
    assert not torch.equal(out.actions[:, 0], out.actions[:, 1])    # candidates differ
    again = model.sample(obs, n_candidates=K, n_steps=3, generator=gen(1))
    assert torch.equal(again.actions, out.actions)
    zc = model.sample(obs, n_candidates=K, n_steps=3, zero_contact=True, generator=gen(1))
    assert torch.equal(zc.contact_frames, torch.zeros_like(zc.contact_frames))
    za = model.sample(obs, n_candidates=K, n_steps=3, zero_acc=True, generator=gen(1))
    assert torch.equal(za.prev_package, torch.zeros_like(za.prev_package))
    reuse = model.sample(obs, n_candidates=K, n_steps=3, prev_package=out.contact_frames[:, 0], generator=gen(1))
    assert torch.equal(reuse.prev_package, out.contact_frames[:, 0])


def test_student_from_teacher_copies_shared_weights(backbone, batch):
    t = teacher(backbone)
    with torch.no_grad():                                          # make trainables non-trivial first
        for p in t.parameters():
            if p.requires_grad:
                p.add_(0.01 * torch.randn(p.shape, generator=gen(7)))
    s = student_from_teacher(t)
    ts = t.state_dict()
    for k, v in s.state_dict().items():
        assert torch.equal(v, ts[k]), k
    g = gen(2)
    rs, wh, pc = torch.randn(3, 16, generator=g), torch.randn(3, 32, 6, generator=g), torch.randn(3, 16, 7, generator=g)
    for a, b in zip(t.hht.proprio(rs, wh, pc), s.hht.proprio(rs, wh, pc)):
        assert torch.equal(a, b)
    h = torch.randn(3, 3, 16, 32, generator=g)
    for a, b in zip(t.heads(h), s.heads(h)):
        assert torch.equal(a, b)
    frames, tau = torch.randn(3, 12, 16, 8, 8, generator=g), torch.rand(3, 12, generator=g)
    text = torch.randn(3, 16, 32, generator=g)
    ft = s.frame_types
    assert torch.equal(t.backbone(frames, tau, ft, text)[0], s.backbone(frames, tau, ft, text)[0])
    assert torch.equal(t.acc.phi[0].weight, s.acc.phi[0].weight) and torch.equal(t.acc.mu, s.acc.mu)
    assert any(isinstance(m, LoRALinear) for m in s.backbone.modules())
    tr_t, tot_t = t.report_params()
    tr_s, tot_s = s.report_params()
    assert tr_s < tr_t and tot_s < tot_t


def test_obs_to_batch_and_checkpoint_round_trip(backbone, batch, tmp_path):
    model = teacher(backbone)
    obs_dicts = [{"rgb": batch["rgb"][i, 0], "robot_state": batch["robot_state"][i],
                  "wrench_hist": batch["wrench_hist"][i], "prev_chunk": batch["prev_chunk"][i],
                  "task": "waffles", "gel": batch["gel"][i], "fields": batch["fields"][i],
                  "fields_prev": batch["fields_prev"][i], "contact_state": batch["contact_state"][i]}
                 for i in range(2)]
    ob = obs_to_batch(obs_dicts)
    assert ob["rgb"].shape == (2, 64, 64, 3) and ob["task_id"].tolist() == [0, 0]
    with pytest.raises(ValueError, match="prev_chunk"):
        obs_to_batch([{k: v for k, v in obs_dicts[0].items() if k != "prev_chunk"}])
    out = model.sample(ob, n_candidates=2, n_steps=2, generator=gen(3))
    save_checkpoint(tmp_path / "teacher", model, "teacher", model.checkpoint_config(), model.normalizers())
    back = load_wam(tmp_path / "teacher", expected_kind="teacher")
    assert torch.equal(back.sample(ob, n_candidates=2, n_steps=2, generator=gen(3)).actions, out.actions)
    save_backbone(tmp_path / "bb", *backbone)
    vae, dit, text = load_backbone(tmp_path / "bb")
    assert text.dim == 32
    assert torch.equal(dit.final_layer.linear.weight, backbone[1].final_layer.linear.weight)
    assert torch.equal(vae.encoder.conv_in.weight, backbone[0].encoder.conv_in.weight)


def test_action_frames_are_relative_to_the_last_executed_action(backbone, batch):
    model = teacher(backbone)
    b = {k: torch.as_tensor(v) if isinstance(v, np.ndarray) else v for k, v in batch.items()}
    x0, _ = model.targets(b)
    ref = b["prev_chunk"][:, -1:].expand(-1, 16, -1)
    unpacked = model.codec.unpack_actions(x0[:, model.sl_action])
    torch.testing.assert_close(unpacked + ref, b["actions"], atol=1e-6, rtol=0)
    # a sampler that returns all-zero frames gives exactly the repeat-last-action chunk
    zeros_h = torch.zeros(4 * 2, 3, model.backbone.tokens_per_frame, model.backbone.width)
    model.integrate = lambda obs, acc, noise, n, zero_contact=False, backbone=None: (torch.zeros_like(noise), zeros_h[:noise.shape[0]])
    out = model.sample(batch, n_candidates=2, n_steps=2, prev_package=torch.zeros(4, 3, 16, 8, 8))
    assert torch.equal(out.actions, ref[:, None].expand(4, 2, 16, 7))


def test_the_gripper_loss_weight_scales_only_the_gripper_channels(backbone):
    """``ModelConfig.grip_loss_weight``: the gripper's two channel copies of each action frame
    weigh g, every other channel 1, mean weight 1; g = 1 is the plain mean (the paper's loss)."""
    from hapticwam.models.contact_codec import ContactCodec
    w = ContactCodec.action_channel_weights(4.0)
    g = schema.ACTION_DIM - 1
    assert w.shape == (16,) and float(w.mean()) == pytest.approx(1.0)
    assert float(w[g]) == pytest.approx(4 * float(w[0])) and float(w[8 + g]) == float(w[g])
    assert torch.equal(ContactCodec.action_channel_weights(1.0), torch.ones(16))
    plain = teacher(backbone)
    weighted = HapticWAM(dataclasses.replace(CFG, grip_loss_weight=4.0), student=False, vae=backbone[0],
                         dit=backbone[1])
    sq = torch.zeros(2, 4, 16, 8, 8)
    sq[:, :, 0] = 1.0                                   # an error on the x channel only
    assert torch.allclose(plain.action_loss(sq), sq.flatten(1).mean(1))
    assert torch.allclose(weighted.action_loss(sq), plain.action_loss(sq) * float(w[0]))
    sq = torch.zeros(2, 4, 16, 8, 8)
    sq[:, :, g] = 1.0                                   # the same error on the gripper channel
    assert torch.allclose(weighted.action_loss(sq), plain.action_loss(sq) * float(w[g]))
    with pytest.raises(ValueError, match="grip_loss_weight"):
        ModelConfig(grip_loss_weight=0.0)


def test_history_noise_perturbs_only_the_read_history_in_training(backbone, batch):
    """``ModelConfig.history_noise``: in training the model reads the previous chunk with Gaussian
    noise on its pose deltas (the aperture column and the encoded action targets untouched); in
    evaluation it reads the chunk as given."""
    b = {k: torch.as_tensor(v) if isinstance(v, np.ndarray) else v for k, v in batch.items()}
    torch.manual_seed(0)
    model = HapticWAM(dataclasses.replace(CFG, history_noise=0.002), student=False, vae=backbone[0],
                      dit=backbone[1])
    pc = b["prev_chunk"].float()
    torch.manual_seed(1)
    noisy = model.noisy_history(pc)
    d = noisy - pc
    assert torch.equal(d[..., 6], torch.zeros_like(d[..., 6]))
    assert 0.0015 < float(d[..., :6].std()) < 0.0025
    model.train()
    a, c = model.encode_observation(b), model.encode_observation(b)
    assert not torch.allclose(a.prev_chunk, c.prev_chunk)             # fresh noise per call
    assert torch.equal(a.prev_chunk[..., 6], pc[..., 6])
    x0_train, _ = model.targets(b)
    model.eval()
    e1, e2 = model.encode_observation(b), model.encode_observation(b)
    assert torch.equal(e1.prev_chunk, pc) and torch.equal(e1.frames, e2.frames)
    x0_eval, _ = model.targets(b)
    assert torch.equal(x0_train, x0_eval)
    with pytest.raises(ValueError, match="history_noise"):
        ModelConfig(history_noise=-0.001)
