"""The object locator: shapes, standardisation, what a policy reads, and that a WAM with one
uses it (frozen, carried by the checkpoint, copied into the student)."""
import dataclasses

import numpy as np
import pytest
import torch

from hapticwam.models.locator import FEATURE_DIM, OFFSET_SCALE_M, LocatorConfig, ObjectLocator

TINY = LocatorConfig(keypoints=4, channels=4, hidden=8)


def _loc(seed=0):
    torch.manual_seed(seed)
    loc = ObjectLocator(TINY)
    loc.pos_mean.copy_(torch.tensor([0.3, -0.14, 0.03]))
    loc.pos_std.copy_(torch.tensor([0.02, 0.02, 0.015]))
    return loc.eval()


def _images(n, seed=0):
    return torch.as_tensor(np.random.default_rng(seed).integers(0, 255, (n, 64, 64, 3), dtype=np.uint8))


def test_shapes_and_label_units():
    loc = _loc()
    im, tid = _images(3), torch.tensor([0, 1, 2])
    z = loc.standardized(im, tid)
    pos = loc(im, tid)
    assert z.shape == pos.shape == (3, 3)
    torch.testing.assert_close(pos, z * loc.pos_std + loc.pos_mean)
    # channel-first float input gives the same estimate as channel-last uint8
    torch.testing.assert_close(loc(im.permute(0, 3, 1, 2).float(), tid), pos)
    # the task enters the head: another task, another estimate from the same image
    assert not torch.allclose(loc(im, torch.tensor([1, 1, 1])), loc(im, torch.tensor([0, 0, 0])))


def test_features_are_standardised_estimate_and_offset_from_tcp():
    loc = _loc()
    im, tid = _images(2), torch.tensor([0, 2])
    tcp = torch.tensor([[0.3, 0.0, 0.2], [0.25, -0.1, 0.1]])
    f = loc.features(im, tid, tcp)
    assert f.shape == (2, FEATURE_DIM)
    torch.testing.assert_close(f[:, :3], loc.standardized(im, tid))
    torch.testing.assert_close(f[:, 3:], (loc(im, tid) - tcp) / OFFSET_SCALE_M)


def test_bad_input_and_config_are_named():
    with pytest.raises(ValueError, match="rgb must be"):
        _loc()(torch.zeros(64, 64, 3), torch.tensor([0]))
    with pytest.raises(ValueError, match="LocatorConfig.keypoints"):
        LocatorConfig(keypoints=0)


def test_wam_with_locator_reads_it_and_checkpoints_it(tmp_path):
    from hapticwam.models.wam import HapticWAM, load_wam, student_from_teacher
    from hapticwam.models.wam_obs import obs_to_batch
    from hapticwam.checkpoint import save_checkpoint
    from tests.models.test_wam import CFG, tiny_backbone
    vae, dit = tiny_backbone()
    torch.manual_seed(0)
    cfg = dataclasses.replace(CFG, object_locator=True)
    model = HapticWAM(cfg, student=True, vae=vae, dit=dit)
    assert model.locator is not None and not any(p.requires_grad for p in model.locator.parameters())
    trained = {id(p) for g in model.param_groups(type("T", (), {"lr_lora": 1.0, "lr_new": 1.0})) for p in g["params"]}
    assert not any(id(p) in trained for p in model.locator.parameters())
    loc = ObjectLocator()
    with torch.no_grad():
        for p in loc.parameters():
            p.normal_(0, 0.2)
    loc.pos_mean.fill_(0.1)
    model.set_locator(loc)
    torch.testing.assert_close(model.locator.head[0].weight, loc.head[0].weight)
    with pytest.raises(ValueError, match="locator config"):
        model.set_locator(ObjectLocator(TINY))
    rng = np.random.default_rng(0)
    obs = [{"rgb": rng.integers(0, 255, (64, 64, 3), dtype=np.uint8), "robot_state": rng.normal(size=16).astype(np.float32),
            "wrench_hist": np.zeros((32, 6), np.float32), "prev_chunk": np.zeros((16, 7), np.float32), "task": "egg"}]
    b = obs_to_batch(obs)
    g = lambda: torch.Generator().manual_seed(1)   # noqa: E731
    out = model.sample(b, n_candidates=2, n_steps=2, generator=g())
    # the locator's estimate reaches the proprio frame: another locator, another chunk
    with torch.no_grad():
        other = ObjectLocator()
        other.pos_mean.fill_(-0.5)
        model2 = HapticWAM(cfg, student=True, vae=vae, dit=dit)
        model2.load_state_dict(model.state_dict())
        for p in model2.hht.proprio.extra_mlp.parameters():
            p.data.normal_(0, 0.5)
        model.hht.proprio.extra_mlp.load_state_dict(model2.hht.proprio.extra_mlp.state_dict())
        out = model.sample(b, n_candidates=2, n_steps=2, generator=g())
        model2.set_locator(other)
        assert not torch.allclose(model2.sample(b, n_candidates=2, n_steps=2, generator=g()).actions, out.actions)
    save_checkpoint(tmp_path / "s", model, "student", model.checkpoint_config(), model.normalizers())
    back = load_wam(tmp_path / "s")
    assert back.cfg.object_locator
    torch.testing.assert_close(back.locator.pos_mean, model.locator.pos_mean)
    assert torch.equal(back.sample(b, n_candidates=2, n_steps=2, generator=g()).actions, out.actions)


def test_student_from_teacher_copies_the_locator():
    from hapticwam.models.wam import HapticWAM, student_from_teacher
    from tests.models.test_wam import CFG, tiny_backbone
    vae, dit = tiny_backbone()
    t = HapticWAM(dataclasses.replace(CFG, object_locator=True), student=False, vae=vae, dit=dit)
    t.locator.pos_mean.fill_(0.25)
    s = student_from_teacher(t)
    torch.testing.assert_close(s.locator.pos_mean, t.locator.pos_mean)
    torch.testing.assert_close(s.locator.conv[0].weight, t.locator.conv[0].weight)


def _state_changes_the_chunk_without_the_proprio_frame(s, b, b2) -> bool:
    """Blind the HHT proprio frame to the robot state; do two states still give two chunks?"""
    g = lambda: torch.Generator().manual_seed(1)   # noqa: E731
    with torch.no_grad():
        s.hht.proprio.state_mlp[0].weight.zero_()
        s.hht.proprio.state_mlp[0].bias.zero_()
        a0 = s.sample(b, n_candidates=2, n_steps=2, generator=g()).actions
        a1 = s.sample(b2, n_candidates=2, n_steps=2, generator=g()).actions
    return not torch.allclose(a0, a1)


def test_state_tokens_extend_the_text_context_and_reach_the_actions():
    from hapticwam.models.wam import HapticWAM, student_from_teacher
    from hapticwam.models.wam_obs import obs_to_batch
    from tests.models.test_wam import CFG, tiny_backbone
    vae, dit = tiny_backbone()
    torch.manual_seed(0)
    cfg = dataclasses.replace(CFG, object_locator=True, state_tokens=2)
    t = HapticWAM(cfg, student=False, vae=vae, dit=dit)
    s = student_from_teacher(t)
    assert s.state_ctx is not None and all(p.requires_grad for p in s.state_ctx.parameters())
    rng = np.random.default_rng(0)
    obs = {"rgb": rng.integers(0, 255, (64, 64, 3), dtype=np.uint8), "robot_state": rng.normal(size=16).astype(np.float32),
           "wrench_hist": np.zeros((32, 6), np.float32), "prev_chunk": np.zeros((16, 7), np.float32), "task": "egg"}
    b = obs_to_batch([obs])
    enc = s.encode_observation({k: torch.as_tensor(v) if isinstance(v, np.ndarray) else v for k, v in b.items()})
    assert enc.text.shape[1] == s.text_embedding(torch.tensor([2])).shape[1] + 2
    g = lambda: torch.Generator().manual_seed(1)   # noqa: E731
    a = s.sample(b, n_candidates=2, n_steps=2, generator=g()).actions
    b2 = obs_to_batch([{**obs, "robot_state": obs["robot_state"] + 1.0}])
    assert _state_changes_the_chunk_without_the_proprio_frame(s, b, b2)   # the context tokens carry it
    with pytest.raises(ValueError, match="state_tokens"):
        dataclasses.replace(CFG, state_tokens=-1)


def test_state_film_starts_as_the_plain_model_and_then_carries_the_state():
    from hapticwam.models.wam import HapticWAM, student_from_teacher
    from hapticwam.models.wam_obs import obs_to_batch
    from tests.models.test_wam import CFG, tiny_backbone
    vae, dit = tiny_backbone()
    torch.manual_seed(0)
    plain = HapticWAM(dataclasses.replace(CFG, object_locator=True), student=True, vae=vae, dit=dit)
    torch.manual_seed(0)
    t = HapticWAM(dataclasses.replace(CFG, object_locator=True, state_film=True), student=False, vae=vae, dit=dit)
    s = student_from_teacher(t)
    assert s.state_film is not None and all(p.requires_grad for p in s.film_maps.parameters())
    missing = s.load_state_dict(plain.state_dict(), strict=False).missing_keys
    assert sorted(missing) == sorted([f"state_film.{i}.{w}" for i in (0, 2) for w in ("bias", "weight")]
                                     + [f"film_maps.{i}.{w}" for i in range(3) for w in ("bias", "weight")])
    rng = np.random.default_rng(0)
    obs = {"rgb": rng.integers(0, 255, (64, 64, 3), dtype=np.uint8), "robot_state": rng.normal(size=16).astype(np.float32),
           "wrench_hist": np.zeros((32, 6), np.float32), "prev_chunk": np.zeros((16, 7), np.float32), "task": "egg"}
    b, b2 = obs_to_batch([obs]), obs_to_batch([{**obs, "robot_state": obs["robot_state"] + 1.0}])
    g = lambda: torch.Generator().manual_seed(1)   # noqa: E731
    # zero-initialised output layer: the same chunks as the model without the FiLM path
    torch.testing.assert_close(s.sample(b, n_candidates=2, n_steps=2, generator=g()).actions,
                               plain.sample(b, n_candidates=2, n_steps=2, generator=g()).actions)
    with torch.no_grad():
        for lin in s.film_maps:
            torch.nn.init.normal_(lin.weight, std=0.5)
    assert _state_changes_the_chunk_without_the_proprio_frame(s, b, b2)   # the FiLM path carries it
    with pytest.raises(ValueError, match="mod_offsets must be"):
        dit(torch.zeros(1, 2, 16, 8, 8), torch.zeros(1, 2), torch.zeros(2, dtype=torch.long),
            torch.zeros(1, 3, dit.cfg.text_dim), mod_offsets=[torch.zeros(1, 2, 9 * dit.width)])


def test_privileged_object_variant_reads_the_object_position():
    from hapticwam.models.wam import HapticWAM
    from hapticwam.models.wam_obs import obs_to_batch
    from hapticwam.policy.replan import HapticWAMPolicy
    from tests.models.test_wam import CFG, tiny_backbone
    vae, dit = tiny_backbone()
    torch.manual_seed(0)
    m = HapticWAM(dataclasses.replace(CFG, privileged_object=True), student=True, vae=vae, dit=dit)
    assert m.locator is None and HapticWAMPolicy(m).needs_privileged
    with torch.no_grad():
        for p in m.hht.proprio.extra_mlp.parameters():
            p.normal_(0, 0.5)
    rng = np.random.default_rng(0)
    obs = {"rgb": rng.integers(0, 255, (64, 64, 3), dtype=np.uint8), "robot_state": rng.normal(size=16).astype(np.float32),
           "wrench_hist": np.zeros((32, 6), np.float32), "prev_chunk": np.zeros((16, 7), np.float32), "task": "egg"}
    with pytest.raises(ValueError, match="object_pos"):
        m.sample(obs_to_batch([obs]), n_candidates=1, n_steps=1)
    g = lambda: torch.Generator().manual_seed(1)   # noqa: E731
    a = m.sample(obs_to_batch([{**obs, "object_pos": np.array([0.3, -0.14, 0.02], np.float32)}]), n_candidates=1,
                 n_steps=2, generator=g()).actions
    b = m.sample(obs_to_batch([{**obs, "object_pos": np.array([0.33, -0.11, 0.02], np.float32)}]), n_candidates=1,
                 n_steps=2, generator=g()).actions
    assert not torch.allclose(a, b)
    with pytest.raises(ValueError, match="alternatives"):
        dataclasses.replace(CFG, privileged_object=True, object_locator=True)


def test_locator_frame_start_reads_the_first_frame_not_the_current_one():
    """ModelConfig.locator_frame="start": the locator reads batch["rgb_start"] (the episode's first
    frame), the rest of the model the current frame; a batch without it is a named error."""
    from hapticwam.models.wam import HapticWAM
    from hapticwam.models.wam_obs import obs_to_batch
    from tests.models.test_wam import CFG, tiny_backbone
    vae, dit = tiny_backbone()
    torch.manual_seed(0)
    with pytest.raises(ValueError, match="locator_frame"):
        dataclasses.replace(CFG, object_locator=True, locator_frame="first")
    model = HapticWAM(dataclasses.replace(CFG, object_locator=True, locator_frame="start"), student=True,
                      vae=vae, dit=dit).eval()
    with torch.no_grad():
        for p in model.locator.parameters():
            p.normal_(0, 0.3)
        for p in model.hht.proprio.extra_mlp.parameters():
            p.normal_(0, 0.5)
    rng = np.random.default_rng(0)
    im = lambda: rng.integers(0, 255, (64, 64, 3), dtype=np.uint8)   # noqa: E731
    base = {"robot_state": rng.normal(size=16).astype(np.float32), "wrench_hist": np.zeros((32, 6), np.float32),
            "prev_chunk": np.zeros((16, 7), np.float32), "task": "egg"}
    cur, start, other = im(), im(), im()
    g = lambda: torch.Generator().manual_seed(1)   # noqa: E731
    run = lambda o: model.sample(obs_to_batch([{**base, **o}]), n_candidates=1, n_steps=2, generator=g()).actions  # noqa: E731
    with pytest.raises(ValueError, match="rgb_start"):
        run({"rgb": cur})
    a = run({"rgb": cur, "rgb_start": start})
    assert not torch.equal(a, run({"rgb": cur, "rgb_start": other}))          # the locator reads rgb_start
    with torch.no_grad():                                                   # ... and only the locator does:
        model.hht.proprio.extra_mlp[-1].weight.zero_()
        model.hht.proprio.extra_mlp[-1].bias.zero_()
    assert torch.equal(run({"rgb": cur, "rgb_start": start}), run({"rgb": cur, "rgb_start": other}))


def test_a_yaw_locator_estimates_the_turn_modulo_a_half_turn():
    from hapticwam.models.locator import YAW_DIM, yaw_of, yaw_target
    torch.manual_seed(0)
    loc = ObjectLocator(dataclasses.replace(TINY, yaw=True)).eval()
    im, tid = _images(3), torch.tensor([0, 1, 2])
    assert loc.outputs(im, tid).shape == (3, 3 + YAW_DIM) and loc(im, tid).shape == (3, 3)
    y = loc.yaw(im, tid)
    torch.testing.assert_close(y.norm(dim=1), torch.ones(3))
    f = loc.features(im, tid, torch.zeros(3, 3), with_yaw=True)
    assert f.shape == (3, FEATURE_DIM + YAW_DIM)
    torch.testing.assert_close(f[:, :FEATURE_DIM], loc.features(im, tid, torch.zeros(3, 3)))
    torch.testing.assert_close(f[:, FEATURE_DIM:], y)
    # the label: a turn and the same turn plus a half turn grip alike
    yaw = np.array([0.3, 0.3 + np.pi, -0.2])
    quat = np.stack([np.cos(yaw / 2), 0 * yaw, 0 * yaw, np.sin(yaw / 2)], 1)
    t = yaw_target(quat)
    np.testing.assert_allclose(t[0], t[1], atol=1e-6)
    np.testing.assert_allclose(yaw_of(t), [0.3, 0.3, -0.2], atol=1e-6)
    with pytest.raises(ValueError, match="trained without yaw"):
        _loc().yaw(im, tid)
    with pytest.raises(ValueError, match="with_yaw needs a locator trained with yaw"):
        _loc().features(im, tid, torch.zeros(3, 3), with_yaw=True)
    with pytest.raises(ValueError, match="LocatorConfig.yaw"):
        LocatorConfig(yaw=1)
