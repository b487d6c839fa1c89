"""Locator training on the shipped sample dataset (tiny sizes): a report with validation errors
in mm, a loadable frozen checkpoint, reuse of a finished run and refusal of another one."""
from pathlib import Path

import numpy as np
import pytest
import torch

from hapticwam.models.locator import LocatorConfig
from hapticwam.checkpoint import CheckpointError
from hapticwam.configs import get_profile
from hapticwam.train.locator import LocatorTrainConfig, load_locator, train_locator, validate_locator

DATA = Path(__file__).resolve().parents[2] / "data_samples" / "dataset"
TINY = LocatorConfig(keypoints=4, channels=4, hidden=8)


def test_train_reuse_refuse_and_load(tmp_path):
    tcfg = LocatorTrainConfig(steps=3, batch_size=4, max_episodes=1, start_frames=0, dataset_frames=True)
    rep = train_locator(DATA, tmp_path / "loc", tcfg, TINY, progress=False)
    assert rep["kind"] == "locator" and rep["steps"] == 3 and rep["train_samples"] > 0
    for k in ("val_err_mm_mean", "val_err_mm_median", "val_err_mm_p90", "val_label_spread_mm"):
        assert np.isfinite(rep[k]) and rep[k] >= 0.0
    loc = load_locator(tmp_path / "loc")
    assert loc.cfg == TINY and not any(p.requires_grad for p in loc.parameters())
    assert torch.all(loc.pos_std > 0)
    # the same run again: reused, not retrained
    assert train_locator(DATA, tmp_path / "loc", tcfg, TINY, progress=False) == rep
    with pytest.raises(CheckpointError, match="another config"):
        train_locator(DATA, tmp_path / "loc", LocatorTrainConfig(steps=4, batch_size=4, max_episodes=1,
                                                                 start_frames=0, dataset_frames=True), TINY,
                      progress=False)


def test_validation_error_is_measured_in_mm():
    class Fixed(torch.nn.Module):                  # predicts the labels + 1 cm in x
        tasks = ("waffles", "carton", "egg")     # its task one-hot's names (ObjectLocator.tasks)
        def __call__(self, rgb, tid):
            return torch.as_tensor(lab[: len(rgb)]) + torch.tensor([0.01, 0.0, 0.0])
    lab = np.random.default_rng(0).normal(size=(10, 3)).astype(np.float32)
    va = {"rgb": np.zeros((10, 64, 64, 3), np.uint8), "task": ["egg"] * 10, "object_pos": lab,
          "contact_state": np.zeros((10, 2, 11), np.float32)}
    out = validate_locator(Fixed(), va, batch=10)
    assert out["val_err_mm_mean"] == pytest.approx(10.0, abs=1e-3)
    assert out["val_err_mm_before_grasp_mean"] == pytest.approx(10.0, abs=1e-3)


def test_profiles():
    assert get_profile("ci").locator.steps < get_profile("quick").locator.steps < get_profile("standard").locator.steps
    assert get_profile("standard").override(["locator.steps=7"]).locator.steps == 7
    with pytest.raises(ValueError, match="steps"):
        LocatorTrainConfig(steps=0)


def test_at_rest_frames_stop_at_the_first_touch_or_motion_per_episode():
    from hapticwam.train.locator import at_rest
    n = 6
    t = np.r_[np.arange(n) * 0.1, np.arange(n) * 0.1]                 # two episodes
    pos = np.zeros((2 * n, 3))
    pos[4:6, 0] = 0.02                                                 # episode 1: carried from tick 4
    cs = np.zeros((2 * n, 2, 11))
    cs[n + 2, 0, 2] = 1.0                                              # episode 2: a pad touches at tick 2
    cs[:, 0, 7] = np.nan                                               # CoP NaN is harmless
    rest = at_rest({"t": t, "object_pos": pos, "contact_state": cs})
    assert rest.tolist() == [True] * 4 + [False] * 2 + [True, True] + [False] * 4


def test_start_frames_are_fresh_starts_labelled_with_the_object_position(tmp_path):
    from hapticwam.configs import get_profile
    from hapticwam.train.locator import start_frames
    sf = start_frames(2, sim=get_profile("ci").sim)
    assert sf["rgb"].shape == (6, 64, 64, 3) and sf["rgb"].dtype == np.uint8
    assert list(sf["task"]) == ["waffles", "waffles", "carton", "carton", "egg", "egg"]
    assert not np.allclose(sf["object_pos"][0], sf["object_pos"][1])          # two different starts
    np.testing.assert_allclose(sf["robot_state"][0, :3], sf["robot_state"][2, :3], atol=1e-4)   # arm at home
    rep = train_locator(DATA, tmp_path / "loc", LocatorTrainConfig(steps=2, batch_size=4, max_episodes=1,
                                                                    start_frames=2, dataset_frames=False),
                        TINY, progress=False)
    assert rep["train_samples"] == 6
    with pytest.raises(ValueError, match="start_frames"):
        train_locator(DATA, tmp_path / "loc2", LocatorTrainConfig(steps=2, start_frames=0, dataset_frames=False), TINY,
                      progress=False)


def test_near_frames_pose_the_arm_near_the_object_independently_of_it(tmp_path):
    """Near frames: fresh starts with the TCP near the objects' start range at poses drawn
    independently of the object (the arm's pose does not predict the label), the scene image
    re-rendered with the arm there; train_locator takes them beside the start frames."""
    from hapticwam.configs import get_profile
    from hapticwam.sim.scene import START_CENTER
    from hapticwam.train.locator import NEAR_XY_M, NEAR_Z_M, near_frames, start_frames
    sim = get_profile("ci").sim
    nf = near_frames(3, sim=sim)
    sf = start_frames(3, sim=sim)
    assert nf["rgb"].shape == (9, 64, 64, 3) and list(nf["task"]) == [t for t in ("waffles", "carton", "egg")
                                                                       for _ in range(3)]
    tcp = nf["robot_state"][:, :3]
    assert np.all(np.abs(tcp[:, :2] - START_CENTER[:2]) <= NEAR_XY_M + 2e-3)      # the IK reached the pose
    assert np.all((tcp[:, 2] >= NEAR_Z_M[0] - 2e-3) & (tcp[:, 2] <= NEAR_Z_M[1] + 2e-3))
    assert np.all(np.linalg.norm(tcp - sf["robot_state"][:, :3], axis=1) > 0.05)   # not the home pose
    # the same starts as their seeds give, the gripper in the picture: the images differ
    assert np.abs(nf["rgb"].astype(int) - sf["rgb"].astype(int)).max() > 50
    again = near_frames(3, sim=sim)
    assert np.array_equal(again["rgb"], nf["rgb"]) and np.array_equal(again["robot_state"], nf["robot_state"])
    rep = train_locator(DATA, tmp_path / "loc", LocatorTrainConfig(steps=2, batch_size=4, max_episodes=1,
                                                                    start_frames=2, near_frames=2,
                                                                    dataset_frames=False),
                        TINY, progress=False)
    assert rep["train_samples"] == 12


def test_a_yaw_locator_trains_on_start_frames_and_reports_its_yaw_error(tmp_path):
    import dataclasses
    tcfg = LocatorTrainConfig(steps=3, batch_size=4, max_episodes=1, start_frames=2, yaw=True)
    rep = train_locator(DATA, tmp_path / "loc", tcfg, dataclasses.replace(TINY, yaw=True), progress=False)
    per_task = [k for k in rep if k.startswith("val_yaw_err_deg_") and k.split("_")[-1] in ("waffles", "carton", "egg")]
    assert per_task
    for k in ("val_yaw_err_deg_mean", "val_yaw_err_deg_p90", "val_yaw_err_deg_zero_yaw", *per_task):
        assert 0.0 <= rep[k] <= 90.0
    loc = load_locator(tmp_path / "loc")
    assert loc.cfg.yaw and loc.outputs(torch.zeros(1, 64, 64, 3, dtype=torch.uint8), torch.tensor([0])).shape == (1, 5)
    with pytest.raises(ValueError, match="LocatorConfig.yaw=False but LocatorTrainConfig.yaw=True"):
        train_locator(DATA, tmp_path / "x", tcfg, TINY, progress=False)
    assert not (tmp_path / "x").exists()
