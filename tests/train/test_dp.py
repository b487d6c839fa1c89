"""Diffusion Policy training on a tiny synthetic dataset (``ci`` settings): demonstrations only,
the observation history of DPWindows, checkpoint + normalisers, metrics.jsonl and report.json."""
import dataclasses
import json

import numpy as np
import pytest
import torch

from hapticwam.configs import WindowConfig
from hapticwam.data.manifest import episode_paths
from hapticwam.data.synthetic import write_synthetic_dataset
from hapticwam.data.windows import WindowSampler
from hapticwam.models.diffusion_policy import DiffusionPolicy, dp_config, load_dp
from hapticwam.checkpoint import load_checkpoint
from hapticwam.configs import DP_SIZE_NAMES, PROFILES, DPTrainConfig, get_profile
from hapticwam.models.diffusion_policy import DP_SIZES
from hapticwam.train.runner import REPORT
from hapticwam.train.dp import DPWindows, demonstration_paths, train_dp



@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("dp") / "data"
    write_synthetic_dataset(root, tactile_grid=(12, 9))
    return root


@pytest.fixture(scope="module")
def trained(dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("dp") / "run"
    report = train_dp(dataset, out, profile="ci", progress=False)
    return out, report


def test_profiles_and_config_checks():
    assert set(PROFILES) == {"ci", "quick", "standard", "paper"} and set(DP_SIZE_NAMES) == set(DP_SIZES)
    paper = get_profile("paper").baseline
    assert (paper.steps, paper.batch_size, paper.size) == (100_000, 64, "paper")
    with pytest.raises(ValueError, match="unknown profile"):
        get_profile("huge")
    with pytest.raises(ValueError, match="warmup"):
        DPTrainConfig(steps=10, warmup=20)
    with pytest.raises(ValueError, match="unknown Diffusion Policy size"):
        DPTrainConfig(size="huge")


def test_only_successful_nominal_demonstrations(dataset):
    train = demonstration_paths(dataset, "train")
    assert train and all("nominal" in p for p in train)
    assert len(episode_paths(dataset, split="train")) > len(train)          # failures exist but are dropped
    assert demonstration_paths(dataset, "val")


def test_dp_windows_carry_the_observation_history(dataset):
    cfg = dp_config("tiny")
    sampler = WindowSampler(demonstration_paths(dataset, "train"), WindowConfig(), seed=0)
    win = DPWindows(sampler, cfg)
    assert len(win) == len(sampler)
    for i in (0, 5, len(win) - 1):
        w, full = win[i], sampler[i]
        assert w["obs_rgb"].shape == (2, 64, 64, 3) and w["obs_rgb"].dtype == np.uint8
        assert w["obs_state"].shape == (2, 16)
        np.testing.assert_array_equal(w["obs_rgb"][-1], full["rgb"][0])      # current frame last
        np.testing.assert_array_equal(w["obs_state"][-1], full["robot_state"])
        ep = sampler.episode(i // sampler.cfg.windows_per_episode)
        t_rgb = ep.arrays["rgb/t"]
        k = max(int(np.searchsorted(t_rgb, full["anchor_t"] - cfg.obs_spacing_s + 1e-9, side="right")) - 1, 0)
        np.testing.assert_array_equal(w["obs_rgb"][0], ep.arrays["rgb/frames"][k])
        assert "rgb" not in w and "fields" not in w                          # only what DP reads
    with pytest.raises(ValueError, match="wrench_history"):
        DPWindows(sampler, dp_config("tiny", wrench_history=16))


def test_train_dp_writes_checkpoint_and_report(trained):
    out, report = trained
    for f in ("weights.safetensors", "config.json", "normalizers.json", "metrics.jsonl", REPORT, "state"):
        assert (out / f).exists(), f
    assert json.loads((out / REPORT).read_text()) == json.loads(json.dumps(report, default=float))
    ci = get_profile("ci").baseline
    assert json.loads((out / "config.json").read_text())["config"]["experiment"]["baseline"] == \
        json.loads(json.dumps(dataclasses.asdict(ci)))                       # the resolved config it ran
    assert report["kind"] == "dp" and report["steps"] == ci.steps and report["batch_size"] == ci.batch_size
    assert report["data"]["train_episodes"] == 3 and report["data"]["val_episodes"] == 3
    assert report["params"]["total"] == DiffusionPolicy(dp_config("tiny")).report_params()[1]
    vl = report["val_loss"]
    assert np.isfinite(vl["initial"]) and vl["final"] < vl["initial"], vl
    act = report["action"]
    for k in ("action_mse_sampled", "action_mse_repeat_last", "action_rmse_pos_mm_sampled",
              "action_rmse_grip_mm_repeat_last", "action_windows"):
        assert np.isfinite(act[k]), k
    assert act["action_windows"] == ci.eval_batches * ci.eval_batch_size
    assert set(report["baselines"]) == {"val_loss_decreased", "action_sampled_beats_repeat_last"}
    lines = [json.loads(ln) for ln in (out / "metrics.jsonl").read_text().splitlines()]
    assert lines[-1]["step"] == ci.steps and "eval/loss" in lines[-1] and "l_eps" in lines[-1]


def test_checkpoint_reloads_the_deployed_policy(trained, dataset):
    out, report = trained
    state, config, norms, meta = load_checkpoint(out, expected_kind="dp")
    assert meta["kind"] == "dp" and config["dp"]["horizon"] == 16 and config["profile"] == "ci"
    policy = load_dp(out)
    assert not policy.training and policy.normalizers() == norms
    assert norms["action"]["min"][6] >= 0.0 and norms["action"]["max"][6] <= 0.0851   # gripper aperture (m)
    win = DPWindows(WindowSampler(demonstration_paths(dataset, "val"), WindowConfig(), seed=1), policy.cfg)
    w = win[0]
    batch = {k: torch.from_numpy(np.asarray(w[k]))[None] for k in ("obs_rgb", "obs_state", "wrench_hist", "task_id")}
    chunk = policy.predict_action_chunk(batch, generator=torch.Generator().manual_seed(0))
    assert chunk.shape == (1, 16, 7) and torch.isfinite(chunk).all()
    with pytest.raises(Exception, match="'dp' checkpoint, but a 'teacher'"):
        load_checkpoint(out, expected_kind="teacher")
