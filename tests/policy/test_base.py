"""The one policy interface: loader by kind, input monitor, the ladder's rung policies."""
import json

import numpy as np
import pytest
import torch

from hapticwam.models.bc import BCConfig, BCNet, BCNorm, feature_layout
from hapticwam.policy.base import InputMonitor, load_any_policy, policy_kind
from hapticwam.policy.bc import BCPolicy
from hapticwam.policy.replay import ReplayPolicy, write_replay_checkpoint
from hapticwam.checkpoint import save_checkpoint


def test_input_monitor_counts_replans_beyond_threshold():
    m = InputMonitor(threshold=5.0)
    m.check({"a": np.array([0.1, -6.0]), "b": np.zeros(3)})
    m.check({"a": np.array([1.0]), "b": np.array([np.nan, 7.0])})
    s = m.summary()
    assert s["replans_checked"] == 2 and s["flagged_replans"] == {"a": 1, "b": 1} and s["n_flags"] == 2
    assert s["max_sigma"]["a"] == 6.0


def _bc_dir(tmp_path, privileged=True):
    n_f = sum(w for _, w, _ in feature_layout(privileged))
    norm = BCNorm((0.0,) * n_f, (1.0,) * n_f, ((0.0,) * 7,) * 16, ((0.01,) * 7,) * 16)
    cfg = BCConfig(privileged=privileged, image=not privileged, hidden=16, layers=1, n_execute=4)
    net = BCNet(cfg, norm)
    kind = "bc_state" if privileged else "bc_image"
    d = tmp_path / kind
    save_checkpoint(d, net, kind, {"model": cfg.__dict__, "train": {}, "data_fingerprint": "x"}, {"bc": norm.to_dict()})
    return d


def _obs(rng, privileged=True):
    o = {"robot_state": rng.normal(size=16).astype(np.float32), "ee_target": np.zeros(3, np.float32),
         "contact_state": np.full((2, 11), np.nan, np.float32), "wrench_hist": np.zeros((32, 6), np.float32),
         "prev_action": np.zeros(7, np.float32), "task": "egg", "t": 0.0, "rgb": np.zeros((64, 64, 3), np.uint8)}
    if privileged:
        o.update(object_pos=np.ones(3, np.float32) * 100.0, object_quat=np.array([1, 0, 0, 0], np.float32),
                 min_grip_n=np.float32(2.0), crush_n=np.float32(6.0))
    return o


def test_loader_dispatches_on_kind_and_bc_replans_every_n_rows(tmp_path):
    rng = np.random.default_rng(0)
    d = _bc_dir(tmp_path)
    pol = load_any_policy(d)
    assert isinstance(pol, BCPolicy) and pol.kind == "bc_state" and pol.needs_privileged
    pol.reset(seed=3)
    rows = [pol.select_action(_obs(rng)) for _ in range(9)]
    assert all(r.shape == (7,) for r in rows)
    assert len(pol.records) == 3 and len(pol.replan_ms) == 3          # n_execute = 4
    json.dumps(pol.record_dicts())
    # an object 100 m away is far outside the training scale: the monitor flags it
    assert pol.monitor.summary()["flagged_replans"].get("object_pos") == 3
    img = load_any_policy(_bc_dir(tmp_path, privileged=False))
    assert img.kind == "bc_image" and not img.needs_privileged
    img.reset(0)
    assert img.select_action(_obs(rng, privileged=False)).shape == (7,)


def test_bc_locator_on_the_start_frame_reads_only_the_first_image():
    """BCConfig.locator_frame="start": the rung asks the rig for the scene image at its first step
    only and hands the locator that image at every replan, until the next reset."""
    from hapticwam.models.locator import ObjectLocator
    rng = np.random.default_rng(0)
    n_f = sum(w for _, w, _ in feature_layout(False))
    norm = BCNorm((0.0,) * n_f, (1.0,) * n_f, ((0.0,) * 7,) * 16, ((0.01,) * 7,) * 16)
    with pytest.raises(ValueError, match="locator_frame"):
        BCConfig(privileged=False, locator=True, crop=0, locator_frame="later")
    with pytest.raises(ValueError, match="locator_frame='start' needs"):
        BCConfig(privileged=False, image=True, locator_frame="start")
    net = BCNet(BCConfig(privileged=False, locator=True, crop=0, locator_frame="start", hidden=16, layers=1,
                         n_execute=2), norm)
    loc = ObjectLocator()
    with torch.no_grad():
        for p in loc.parameters():
            p.normal_(0, 0.3)
    net.set_locator(loc)
    seen = []
    orig = net.locator.features
    net.locator.features = lambda im, *a: seen.append(im.clone()) or orig(im, *a)
    pol = BCPolicy(net, "bc_locator", n_execute=2)
    first = _obs(rng, privileged=False)
    first["rgb"] = rng.integers(0, 255, (64, 64, 3), dtype=np.uint8)
    assert pol.image_keys() == ("rgb",)
    pol.select_action(first)
    assert pol.image_keys() == ()                                   # no more renders this episode
    later = {**first, "rgb": 255 - first["rgb"]}
    for _ in range(3):
        pol.select_action(later)
    assert len(seen) == 2 and all(torch.equal(im, seen[0]) for im in seen)
    assert torch.equal(seen[0][0].permute(1, 2, 0).to(torch.uint8), torch.as_tensor(first["rgb"]))
    pol.reset(1)
    assert pol.image_keys() == ("rgb",)
    pol.select_action(later)
    assert torch.equal(seen[-1][0].permute(1, 2, 0).to(torch.uint8), torch.as_tensor(later["rgb"]))


def _grip_obs(measured, commanded):
    rs = np.zeros(16, np.float32)
    rs[9] = measured
    return {"robot_state": rs, "prev_action": np.array([0, 0, 0, 0, 0, 0, commanded], np.float32)}


def test_grip_contact_trigger_fires_once_per_closing_on_an_object():
    from hapticwam.policy.base import GripContactTrigger
    trig = GripContactTrigger(lag_m=0.001, stall_m=0.0002)
    # free closing: the measured aperture follows the command down -- no contact
    fired = [trig.update(_grip_obs(m, m - 0.004)) for m in (0.080, 0.076, 0.072, 0.068, 0.064)]
    # the fingers meet a 44 mm egg: the measurement stalls while the command goes on down
    fired += [trig.update(_grip_obs(0.044, c)) for c in (0.0435, 0.0425, 0.0420, 0.0415, 0.0415)]
    assert fired == [False] * 6 + [True] + [False] * 3          # once, when the lag passes 1 mm
    assert trig.fired == 1
    assert not trig.update(_grip_obs(0.050, 0.070))              # released: the command opens, re-armed
    trig.update(_grip_obs(0.044, 0.044))
    assert trig.update(_grip_obs(0.044, 0.0425))                 # the next grasp fires again
    # a slow closing (0.6 mm a step) that follows its command is not a contact
    trig.reset()
    assert not any(trig.update(_grip_obs(0.050 - 6e-4 * i, 0.050 - 6e-4 * (i + 1))) for i in range(10))


def test_bc_contact_replan_replans_at_the_step_after_the_gripper_detects_the_object(tmp_path):
    rng = np.random.default_rng(0)
    n_f = sum(w for _, w, _ in feature_layout(True))
    norm = BCNorm((0.0,) * n_f, (1.0,) * n_f, ((0.0,) * 7,) * 16, ((0.01,) * 7,) * 16)
    for contact_replan, want in ((False, 1), (True, 2)):
        net = BCNet(BCConfig(hidden=16, layers=1, n_execute=16, contact_replan=contact_replan), norm)
        pol = BCPolicy(net, "bc_state", n_execute=16)
        o = _obs(rng)
        for i, (meas, cmd) in enumerate([(0.07, 0.066), (0.066, 0.062), (0.044, 0.043), (0.044, 0.042),
                                         (0.044, 0.041), (0.044, 0.041)]):
            o["robot_state"][9], o["prev_action"][6] = meas, cmd
            pol.select_action(o)
        assert len(pol.records) == want
        if contact_replan:                       # fired at step 3 (lag 2 mm, stalled): replanned at step 4
            assert pol.records[1]["contact_replan"] and not pol.records[0]["contact_replan"]


def test_loader_refuses_a_kind_it_cannot_run(tmp_path):
    save_checkpoint(tmp_path / "bb", torch.nn.Linear(1, 1), "backbone", {}, {})
    assert policy_kind(tmp_path / "bb") == "backbone"
    with pytest.raises(ValueError, match="a 'backbone' checkpoint is not a policy"):
        load_any_policy(tmp_path / "bb")


def test_replay_reproduces_the_expert(tmp_path):
    """Rung 0: the expert's own rows replayed from its start place the object."""
    from hapticwam.configs import SimConfig
    from hapticwam.sim.env import make_env
    write_replay_checkpoint(tmp_path / "replay")
    pol = load_any_policy(tmp_path / "replay")
    assert isinstance(pol, ReplayPolicy)
    env = make_env("carton", SimConfig(render=False))
    obs, _ = env.reset(seed=102)
    pol.reset(seed=102)
    while env.time < env.cfg.episode_seconds - 1e-9:
        obs, *_ = env.step(pol.select_action(obs))
    assert env.outcome().success
    tr = pol.trace("carton", 102)
    assert bool(tr["success"]) and tr["actions"].shape[1] == 7
    env.close()


def _assert_images_asked_exactly_at_replans(pol, obs_fn, steps, want):
    """``image_keys()`` before each call names ``want`` exactly when that call replans."""
    pol.reset(seed=1)
    asked = []
    for _ in range(steps):
        keys, n0 = pol.image_keys(), len(pol.records)
        pol.select_action(obs_fn())
        asked.append((tuple(keys), len(pol.records) > n0))
    assert all((k == want) == replanned and (k == ()) != replanned for k, replanned in asked), asked
    assert sum(r for _, r in asked) >= 2


def test_image_keys_name_the_images_of_the_next_call(tmp_path, teacher, student, env_obs):
    from hapticwam.configs import PolicyConfig
    from hapticwam.policy.replan import HapticWAMPolicy
    rng = np.random.default_rng(0)
    img = load_any_policy(_bc_dir(tmp_path, privileged=False))
    _assert_images_asked_exactly_at_replans(img, lambda: _obs(rng, privileged=False), 9, ("rgb",))
    state = load_any_policy(_bc_dir(tmp_path))
    state.reset(seed=1)
    assert all(state.image_keys() == () and state.select_action(_obs(rng)) is not None for _ in range(5))
    cfg = PolicyConfig(n_candidates=2, flow_steps=1)
    _assert_images_asked_exactly_at_replans(HapticWAMPolicy(student, cfg), lambda: dict(env_obs), 12, ("rgb",))
    _assert_images_asked_exactly_at_replans(HapticWAMPolicy(teacher, cfg), lambda: dict(env_obs), 12, ("rgb", "gel"))
    assert ReplayPolicy().image_keys() == ()


def test_a_touch_history_rung_computes_tick_by_tick_the_pinch_features_it_was_trained_on():
    """BCConfig.touch_history: fed a demonstration's observations tick by tick, the policy's pinch
    features are those training reads from the recorded episode (hapticwam.models.bc.pinch_history)."""
    from pathlib import Path
    from hapticwam.data.episode import load_episode
    from hapticwam.data.ticks import tick_samples
    from hapticwam.models.bc import pinch_history
    root = Path(__file__).resolve().parents[2] / "data_samples" / "dataset" / "episodes"
    ep = load_episode(sorted(root.glob("carton_nominal_*.npz"))[0])
    s = tick_samples(ep, with_rgb=False)
    want = pinch_history(s["robot_state"], s["contact_state"])
    assert want[:, 0].any() and not want[:, 0].all()                  # the demonstration pinches, not throughout
    layout = feature_layout(True, touch_history=True)
    n_f = sum(w for _, w, _ in layout)
    norm = BCNorm((0.0,) * n_f, (1.0,) * n_f, ((0.0,) * 7,) * 16, ((0.01,) * 7,) * 16)
    pol = BCPolicy(BCNet(BCConfig(privileged=True, touch_history=True, hidden=16, layers=1), norm), "bc_state",
                   n_execute=4)
    pol.reset(0)
    got = []
    for i in range(len(s["t"])):
        obs = {"robot_state": s["robot_state"][i], "ee_target": s["ee_target"][i],
               "contact_state": s["contact_state"][i], "wrench_hist": s["wrench"][i][None],
               "prev_action": s["prev_action"][i], "task": "carton", "t": float(s["t"][i]),
               "object_pos": s["object_pos"][i], "object_quat": s["object_quat"][i],
               "min_grip_n": np.float32(2.0), "crush_n": np.float32(6.0)}
        pol.select_action(obs)
        got.append(pol._pinch_now.copy())
    np.testing.assert_array_equal(np.stack(got), want)
    assert "pinch_log_stiffness" in pol.monitor.summary()["max_sigma"]
