"""The ladder's BC heads: floored normaliser, action representation, a fit that learns."""
import numpy as np
import pytest
import torch

from hapticwam.models.bc import (BCConfig, BCNet, BCNorm, PinchHistory, chunk_to_target, feature_layout,
                                 obs_features, pinch_history, target_to_chunk)


def _batch(n, rng):
    return {"robot_state": rng.normal(size=(n, 16)).astype(np.float32),
            "ee_target": rng.normal(size=(n, 3)).astype(np.float32),
            "contact_state": np.where(rng.random((n, 2, 11)) < 0.1, np.nan, rng.normal(size=(n, 2, 11))),
            "wrench": rng.normal(size=(n, 6)), "prev_action": rng.normal(size=(n, 7)),
            "task": ["waffles", "carton", "egg"] * (n // 3) + ["egg"] * (n % 3),
            "object_pos": rng.normal(size=(n, 3)), "object_quat": np.tile([1.0, 0, 0, 0], (n, 1)),
            "min_grip_n": rng.uniform(1, 5, n), "crush_n": rng.uniform(5, 15, n)}


def test_features_match_layout_and_have_no_nan():
    rng = np.random.default_rng(0)
    for priv in (True, False):
        f = obs_features(_batch(7, rng), priv)
        assert f.shape == (7, sum(w for _, w, _ in feature_layout(priv)))
        assert np.isfinite(f).all()


def test_hidden_forces_apart_from_the_object_pose():
    """``BCConfig.hidden_forces`` splits rung 1's privileged features: the object pose without the
    hidden holding / crushing forces, or the forces beside the locator; None keeps the rung-1 layout."""
    b = _batch(6, np.random.default_rng(3))
    full = obs_features(b, True)
    assert BCConfig(privileged=True).uses_hidden_forces and not BCConfig(privileged=False, locator=True, crop=0).uses_hidden_forces
    np.testing.assert_array_equal(obs_features(b, True, True), full)
    pose_only = obs_features(b, True, False)
    np.testing.assert_array_equal(pose_only, full[:, :-2])
    forces = obs_features(b, False, True)
    np.testing.assert_array_equal(forces[:, -2:], full[:, -2:])
    np.testing.assert_array_equal(forces[:, :-2], obs_features(b, False))
    assert [n for n, _, _ in feature_layout(False, True)][-1] == "log_min_grip_crush_n"
    assert "object_pos" not in [n for n, _, _ in feature_layout(False, True)]
    with pytest.raises(ValueError, match="hidden_forces"):
        BCConfig(hidden_forces=1)


def _squeeze(stiffness_n_per_m, forces=(0.0, 0.1, 1.0, 2.0, 3.0), a_contact=0.050):
    """Apertures and pad forces of a squeeze on an object of the given stiffness (contact at 0.1 N)."""
    ap = [a_contact + 0.002, a_contact] + [a_contact - f / stiffness_n_per_m for f in forces[2:]]
    return np.asarray(ap), np.asarray([[f, f] for f in forces])


def test_pinch_history_tells_a_soft_object_from_a_stiff_one_and_forgets_a_released_pinch():
    """Before both pads press: zeros; from then on how far the pads closed and the force per metre of it."""
    feats = {}
    for name, k in (("soft", 6e3), ("stiff", 2e5)):
        ap, fz = _squeeze(k, forces=(0.0, 0.4, 1.0, 2.0, 3.0))
        h = PinchHistory()
        feats[name] = np.stack([h.update(a, f) for a, f in zip(ap, fz)])
    for f in feats.values():
        np.testing.assert_array_equal(f[0], 0.0)                     # no pinch yet
        assert f[1, 0] == 1.0 and f[1, 1] == 0.0                      # the pinch starts here
        assert (f[2:, 0] == 1.0).all() and (np.diff(f[1:, 1]) > 0).all()
    np.testing.assert_allclose(feats["soft"][-1, 1], 3.0 / 6e3, rtol=1e-4)
    np.testing.assert_allclose(feats["soft"][-1, 2], np.log(3.0 / (3.0 / 6e3)), rtol=1e-4)
    # log(2e5 / 6e3) = 3.5, less where the stiff indent is below its 0.01 mm floor
    assert (feats["stiff"][2:, 2] > feats["soft"][2:, 2] + 2.5).all()
    h = PinchHistory()
    h.update(0.05, [1.0, 1.0])
    assert h.update(0.049, [0.0, 2.0])[0] == 1.0                      # one pad still presses: the same pinch
    np.testing.assert_array_equal(h.update(0.06, [0.0, 0.0]), 0.0)   # released
    assert h.update(0.04, [1.0, 1.0])[1] == 0.0                       # a new pinch from its own contact


def test_pinch_history_of_an_episode_is_the_tick_by_tick_one_and_joins_the_features_last():
    rng = np.random.default_rng(3)
    ap, fz = _squeeze(2e4)
    rs = np.zeros((len(ap), 16), np.float32)
    rs[:, 9] = ap
    cs = rng.normal(size=(len(ap), 2, 11)).astype(np.float32)
    cs[:, :, 2] = fz
    h = PinchHistory()
    np.testing.assert_array_equal(pinch_history(rs, cs), np.stack([h.update_state(r, c) for r, c in zip(rs, cs)]))
    assert pinch_history(rs[:0], cs[:0]).shape == (0, 3)
    b = _batch(len(ap), rng)
    with pytest.raises(ValueError, match="pinch_history"):
        obs_features(b, False, touch_history=True)
    b["pinch_history"] = pinch_history(rs, cs)
    f = obs_features(b, False, touch_history=True)
    layout = feature_layout(False, touch_history=True)
    assert f.shape[1] == sum(w for _, w, _ in layout) == obs_features(b, False).shape[1] + 3
    assert [n for n, _, _ in layout][-3:] == ["pinch_on", "pinch_indent", "pinch_log_stiffness"]
    np.testing.assert_array_equal(f[:, -3:], b["pinch_history"])
    np.testing.assert_array_equal(f[:, :-3], obs_features(b, False))
    norm = BCNorm.fit(f, np.zeros((len(f), 16, 7)), False, touch_history=True)
    assert len(norm.feat_std) == f.shape[1] and norm.feat_std[-2] >= 1e-4


def test_target_chunk_round_trip():
    c = np.random.default_rng(1).normal(size=(5, 16, 7)).astype(np.float32)
    ap = np.array([0.01, 0.02, 0.03, 0.04, 0.05], np.float32)
    np.testing.assert_allclose(target_to_chunk(chunk_to_target(c, ap), ap), c, atol=1e-5)
    # cumulative positions: the last row of the target is the sum of the deltas
    np.testing.assert_allclose(chunk_to_target(c, ap)[:, -1, :3], c[..., :3].sum(1), atol=1e-5)
    # the aperture relative to the commanded one: "keep closing" / "stop" instead of a width
    np.testing.assert_allclose(chunk_to_target(c, ap)[..., 6], c[..., 6] - ap[:, None], atol=1e-6)


def test_aperture_command_column():
    from hapticwam.models.bc import APERTURE_CMD
    b = _batch(4, np.random.default_rng(7))
    np.testing.assert_array_equal(obs_features(b, True)[:, APERTURE_CMD], b["prev_action"][:, 6].astype(np.float32))


def test_norm_floors_a_constant_input():
    """A dimension constant in the demonstrations gets its floor, not 1e-6: a 1e-4 deviation at
    deployment stays far below the input monitor's 5 sigma."""
    rng = np.random.default_rng(2)
    f = obs_features(_batch(30, rng), True)
    f[:, 3] = 0.25                        # a rotation term the demonstrations never change
    y = chunk_to_target(rng.normal(size=(30, 16, 7)).astype(np.float32))
    y[:, :, 4] = 0.0                      # a rotation delta never used
    n = BCNorm.fit(f, y, True)
    assert n.feat_std[3] == pytest.approx(1e-2)
    assert np.asarray(n.target_std)[:, 4] == pytest.approx(1e-2)
    assert (0.25 + 1e-4 - n.feat_mean[3]) / n.feat_std[3] < 0.1
    assert BCNorm.from_dict(n.to_dict()) == n


def test_net_learns_a_state_to_chunk_map():
    torch.manual_seed(0)
    rng = np.random.default_rng(3)
    b = _batch(96, rng)
    f = obs_features(b, True)
    y = np.repeat(f[:, None, :7], 16, 1).astype(np.float32) * 0.01     # a learnable target
    net = BCNet(BCConfig(hidden=64, layers=2), BCNorm.fit(f, y, True))
    opt = torch.optim.Adam(net.parameters(), 3e-3)
    F, Y = torch.as_tensor(f), torch.as_tensor(y)
    first = float(net.loss(F, None, Y))
    for _ in range(150):
        loss = net.loss(F, None, Y)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert float(loss) < 0.3 * first
    assert net.predict(f[:2]).shape == (2, 16, 7)


def test_image_rung_needs_an_image():
    rng = np.random.default_rng(4)
    f = obs_features(_batch(6, rng), False)
    net = BCNet(BCConfig(privileged=False, image=True, hidden=32, layers=1), BCNorm.fit(f, np.zeros((6, 16, 7)), False))
    out = net.predict(f, np.zeros((6, 64, 64, 3), np.uint8))
    assert out.shape == (6, 16, 7)
    with pytest.raises(ValueError, match="scene image"):
        net.predict(f)
    with pytest.raises(ValueError, match="object pose"):
        BCConfig(privileged=False, image=False)


def test_locator_rung_reads_the_frozen_locator_with_the_task_and_tcp():
    from hapticwam.models.bc import TASK_COL
    from hapticwam.models.locator import ObjectLocator
    from hapticwam.data import schema
    rng = np.random.default_rng(5)
    b = _batch(6, rng)
    f = obs_features(b, False)
    # the task one-hot sits where the rung reads it
    np.testing.assert_array_equal(f[:, TASK_COL:TASK_COL + 3].argmax(1), [schema.TASKS.index(t) for t in b["task"]])
    torch.manual_seed(0)
    with pytest.raises(ValueError, match="crop must be 0"):
        BCConfig(privileged=False, locator=True)
    net = BCNet(BCConfig(privileged=False, locator=True, crop=0, hidden=32, layers=1), BCNorm.fit(f, np.zeros((6, 16, 7)), False))
    assert not any(p.requires_grad for p in net.locator.parameters())
    im = rng.integers(0, 255, (6, 64, 64, 3), dtype=np.uint8)
    with pytest.raises(ValueError, match="scene image"):
        net.predict(f)
    before = net.predict(f, im)
    loc = ObjectLocator()
    with torch.no_grad():
        for p in loc.parameters():
            p.normal_(0, 0.3)
    net.set_locator(loc)
    after = net.predict(f, im)
    assert after.shape == (6, 16, 7) and not np.allclose(before, after)   # the estimate reaches the head
    net.train()
    assert net.training and not net.locator.training                      # the locator stays in eval mode
    with pytest.raises(ValueError, match="no object locator"):
        BCNet(BCConfig(hidden=32, layers=1), BCNorm.fit(obs_features(b, True), np.zeros((6, 16, 7)), True)).set_locator(loc)


def test_a_yaw_rung_reads_the_locators_yaw_and_needs_a_yaw_locator():
    from hapticwam.models.locator import LocatorConfig, ObjectLocator
    with pytest.raises(ValueError, match="locator_yaw needs locator=True"):
        BCConfig(privileged=True, locator_yaw=True)
    rng = np.random.default_rng(6)
    b = _batch(6, rng)
    f = obs_features(b, False)
    net = BCNet(BCConfig(privileged=False, locator=True, crop=0, hidden=32, layers=1, locator_yaw=True),
                BCNorm.fit(f, np.zeros((6, 16, 7)), False))
    assert net.locator.cfg.yaw
    with pytest.raises(ValueError, match="locator_yaw=True needs a locator trained with yaw=True"):
        net.set_locator(ObjectLocator(LocatorConfig(), tasks=net.tasks))
    torch.manual_seed(1)
    loc = ObjectLocator(LocatorConfig(yaw=True), tasks=net.tasks)
    net.set_locator(loc)
    im = rng.integers(0, 255, (6, 64, 64, 3), dtype=np.uint8)
    before = net.predict(f, im)
    with torch.no_grad():                                  # only the yaw outputs of the head change ...
        net.locator.head[-1].weight[3:].normal_(0, 0.5)
        net.locator.head[-1].bias[3:].normal_(0, 0.5)
    assert not np.allclose(before, net.predict(f, im))     # ... and the rung's chunk follows them
