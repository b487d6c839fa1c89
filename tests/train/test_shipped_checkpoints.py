"""The shipped teacher and student (data_samples/checkpoints, standard profile) load and their
reports say what the README and data_samples/README.md claim: both beat the majority-class
event baseline and the repeat-last-action baseline on their dataset's validation windows, and
each carries an action readout that reads the expert's chunks far closer than not moving."""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from hapticwam.models.wam import load_wam

CKPTS = Path(__file__).resolve().parents[2] / "data_samples" / "checkpoints"


@pytest.mark.parametrize("kind", ["teacher", "student"])
def test_shipped_checkpoint_loads_and_beats_both_baselines(kind):
    report = json.loads((CKPTS / kind / "report.json").read_text())
    assert report["kind"] == kind and report["profile"] == "standard"
    ev, act = report["event"], report["action"]
    assert ev["event_accuracy"] > ev["event_majority_accuracy"]
    assert ev["event_macro_f1"] > ev["event_majority_macro_f1"]
    assert act["action_mse_sampled"] < act["action_mse_repeat_last"]
    assert report["learning_works"] is True
    model = load_wam(CKPTS / kind, expected_kind=kind)
    assert model.student == (kind == "student")
    assert model.action_repr == "target" and not model.action_residual
    # the report was written for these weights: same parameter counts (the readout, fitted after, apart)
    trainable, total = model.report_params()
    n_readout = sum(p.numel() for p in model.readout.parameters())
    assert (trainable, total - n_readout) == (report["params"]["trainable"], report["params"]["total"])
    # the action readout (models.readout) beats not moving on its validation windows
    ro = json.loads((CKPTS / kind / "readout.json").read_text())
    assert ro["kind"] == kind and ro["val_readout"]["pos_mm"] < 0.2 * ro["val_no_move"]["pos_mm"]


def test_shipped_locator_follows_the_object():
    """The shipped object locator (trained on rendered start frames) beats the mean start position
    from afar on its validation episodes, and its estimate moves with the object when only the
    object moves (the shortcut it must not take: reading where the arm heads)."""
    import torch
    from hapticwam.configs import get_profile
    from hapticwam.data import schema
    from hapticwam.models.locator import LocatorConfig
    from hapticwam.sim.env import make_env
    from hapticwam.train.locator import LocatorTrainConfig, load_locator
    loc = load_locator(CKPTS / "locator")
    assert loc.cfg == LocatorConfig()
    doc = json.loads((CKPTS / "locator" / "config.json").read_text())
    assert doc["config"]["train"]["start_frames"] == LocatorTrainConfig().start_frames
    report = json.loads((CKPTS / "locator" / "report.json").read_text())
    assert report["val_err_mm_far"] < 0.5 * report["val_err_mm_far_mean_position"]
    env = make_env("waffles", get_profile("ci").sim)
    try:
        est = []
        for dx in (-0.03, 0.03):
            env.reset(seed=101)
            obs = env.shift_object(dx, 0.0)
            est.append(loc(torch.as_tensor(obs["rgb"][None]), torch.tensor([schema.TASKS.index("waffles")]))[0].numpy())
    finally:
        env.close()
    assert 0.045 < est[1][0] - est[0][0] < 0.075                    # a 6 cm move, seen as 4.5-7.5 cm
    assert abs(est[1][1] - est[0][1]) < 0.01


def test_legacy_replan_keys_are_dropped_on_load_and_read_as_the_policy():
    """The shipped WAMs' model configs predate the policy section: their ``n_candidates`` /
    ``flow_steps`` are dropped by the loader and become the default replan settings; any other
    unknown model key is still refused in one line."""
    from hapticwam.checkpoint import load_checkpoint
    from hapticwam.configs import LEGACY_MODEL_KEYS, ModelConfig
    from hapticwam.models.wam import wam_from_checkpoint
    from hapticwam.policy.replan import checkpoint_policy, load_policy
    state, config, normalizers, _ = load_checkpoint(CKPTS / "student", "student")
    assert set(LEGACY_MODEL_KEYS) <= set(config["model"])
    assert not set(LEGACY_MODEL_KEYS) & {f.name for f in dataclasses.fields(ModelConfig)}
    assert "n_candidates" not in wam_from_checkpoint(state, config, normalizers).checkpoint_config()["model"]
    assert (checkpoint_policy(CKPTS / "student").n_candidates, checkpoint_policy(CKPTS / "student").flow_steps) == (4, 4)
    assert load_policy(CKPTS / "student").cfg == checkpoint_policy(CKPTS / "student")
    bad = {**config, "model": {**config["model"], "bogus": 1}}
    with pytest.raises(ValueError, match=r"^ModelConfig: unknown config keys \['bogus'\]$"):
        wam_from_checkpoint(state, bad, normalizers)


@pytest.mark.parametrize("kind", ["teacher", "student"])
def test_shipped_policies_act_as_when_they_were_shipped(kind):
    """The shipped teacher and student, replanning with four candidates and four Euler steps (as deployed until session 15), give the actions
    they gave when they were shipped (data_samples/checkpoints/reference_actions.npz: the first 16
    actions from seed 101 on each task, recorded at 0ed0dea, before session 14's restructuring, and
    again in session 18 for their grip-relabelled readouts; 1e-5 m / rad leaves room for another
    CPU's float summation order)."""
    import numpy as np
    from hapticwam.configs import get_profile
    from hapticwam.policy.base import load_any_policy
    from hapticwam.sim.collect import record_episode
    from hapticwam.sim.env import make_env
    ref = np.load(CKPTS / "reference_actions.npz")
    policy = load_any_policy(CKPTS / kind)
    assert (policy.n_candidates, policy.flow_steps) == (1, 1)        # deployed since session 15 (readout)
    # the references were recorded with four candidates and four Euler steps, as deployed then
    policy.cfg = policy.cfg.replace(readout_candidates=None, readout_flow_steps=None)
    assert (policy.n_candidates, policy.flow_steps) == (4, 4)
    for task in ("waffles", "carton", "egg"):
        want = ref[f"{kind}_{task}"]
        acts = []

        def act(obs):
            if len(acts) == len(want):
                return None                                  # ends the episode early
            acts.append(np.asarray(policy.select_action(obs), np.float64))
            return acts[-1]
        env = make_env(task, get_profile("quick").sim, record=True)
        try:
            policy.reset(seed=policy.cfg.seed * 1_000_003 + 101)
            record_episode(env, 101, kind="nominal", source="rollout", policy_fn=act)
        finally:
            env.close()
        np.testing.assert_allclose(np.stack(acts), want, atol=1e-5, err_msg=f"{kind} on {task}")


def test_shipped_yaw_locator_sees_how_a_box_is_turned():
    """The shipped yaw locator (session 22) estimates a box's turn from the start frame within a few
    degrees, where answering "not turned" errs by the start range's ~10 degrees."""
    import numpy as np
    import torch
    from hapticwam.configs import get_profile
    from hapticwam.data import schema
    from hapticwam.models.locator import yaw_of, yaw_target
    from hapticwam.sim.env import make_env
    from hapticwam.train.locator import load_locator
    loc = load_locator(CKPTS / "locator_yaw")
    assert loc.cfg.yaw
    report = json.loads((CKPTS / "locator_yaw" / "report.json").read_text())
    assert report["val_yaw_err_deg_waffles"] < 0.6 * report["val_yaw_err_deg_zero_yaw"]
    env = make_env("carton", get_profile("ci").sim)
    env.privileged_obs = True
    try:
        err, zero = [], []
        for seed in range(101, 109):
            obs = env.reset(seed=seed)[0]
            est = loc.yaw(torch.as_tensor(obs["rgb"][None]), torch.tensor([schema.TASKS.index("carton")])).numpy()
            truth = yaw_of(yaw_target(obs["object_quat"][None]))
            d = yaw_of(est) - truth
            err.append(np.degrees(abs((d[0] + np.pi / 2) % np.pi - np.pi / 2)))
            zero.append(np.degrees(abs(truth[0])))
    finally:
        env.close()
    assert np.mean(err) < 6.0 and np.mean(err) < 0.5 * np.mean(zero)
