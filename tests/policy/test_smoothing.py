"""Pose smoothing of a sampled chunk: the anchored Whittaker smoother and its use in the replan loop."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from hapticwam.configs import PolicyConfig
from hapticwam.policy.replan import HapticWAMPolicy
from hapticwam.policy.smoothing import smooth_pose_rows, whittaker_matrix

from tests.policy.test_replan import SampleSpy, chunks, fabricate, obs_at


def test_lam_zero_is_the_identity():
    np.testing.assert_allclose(whittaker_matrix(16, 0.0), np.eye(16), atol=1e-12)
    rows = np.random.default_rng(0).normal(size=(16, 7)).astype(np.float32)
    np.testing.assert_array_equal(smooth_pose_rows(rows, 0.0), rows)


def test_constant_acceleration_from_the_anchor_passes_unchanged():
    """Cumulative targets quadratic in time through the anchor (y_-1 = 0) are in the penalty's
    null space: the smoother leaves them, however strong."""
    k = np.arange(1, 17, dtype=np.float64)
    cum = 0.002 * k + 0.0004 * k ** 2                       # m
    rows = np.zeros((16, 7))
    rows[:, 0] = np.diff(cum, prepend=0.0)
    rows[:, 6] = np.linspace(0.08, 0.05, 16)
    np.testing.assert_allclose(smooth_pose_rows(rows, 1e3), rows, atol=1e-9)


def test_jitter_shrinks_the_aperture_stays_and_the_anchor_holds():
    """A held pose whose cumulative targets scatter 1.2 mm about it, independently per row (the
    model samples cumulative targets, so its deltas jitter about 1.7 mm from row to row, as the
    shipped teacher's do while it closes): the smoothed chunk moves far less; the aperture rows are
    untouched."""
    rng = np.random.default_rng(1)
    noisy = np.zeros((200, 16, 7), np.float32)
    cum = rng.normal(0.0, 1.2e-3, size=(200, 16, 6))
    noisy[..., :6] = np.diff(cum, axis=1, prepend=np.zeros((200, 1, 6)))
    noisy[..., 6] = 0.05
    out = smooth_pose_rows(noisy, 10.0)
    np.testing.assert_array_equal(out[..., 6], noisy[..., 6])
    path_raw = np.abs(np.cumsum(noisy[..., :3], 1)).mean()
    path_s = np.abs(np.cumsum(out[..., :3], 1)).mean()
    step_raw, step_s = np.abs(noisy[..., :3]).mean(), np.abs(out[..., :3]).mean()
    assert step_s < 0.2 * step_raw                          # row-to-row motion
    assert path_s < path_raw                                # and the wander of the whole chunk
    # the first row stays near the commanded pose (the anchor), not at the chunk's mean
    assert np.abs(np.cumsum(out[..., :3], 1)[:, 0]).mean() < np.abs(noisy[:, 0, :3]).mean()


def test_bad_lam_is_refused():
    with pytest.raises(ValueError, match="lam"):
        whittaker_matrix(16, -1.0)
    with pytest.raises(ValueError, match="PolicyConfig.pose_smoothing"):
        PolicyConfig(pose_smoothing=-0.5)
    with pytest.raises(ValueError, match="PolicyConfig.pose_smoothing"):
        PolicyConfig(pose_smoothing=float("nan"))


def test_the_policy_executes_the_smoothed_chosen_chunk(student, env_obs, monkeypatch):
    """PolicyConfig.pose_smoothing: the executed chunk is the chosen candidate smoothed (pose rows
    only); the record keeps the raw candidates and the executed chunk."""
    cand = torch.cat([chunks(aperture_end=0.045, n=1) for _ in range(4)], 1)   # (1, 4, 16, 7)
    cand[0, :, :, :3] = torch.from_numpy(np.random.default_rng(2).normal(0.0, 2e-3, size=(4, 16, 3))).float()
    for lam in (0.0, 10.0):
        monkeypatch.undo()
        SampleSpy(student, monkeypatch, fabricate(actions=cand, p_none=0.1))
        policy = HapticWAMPolicy(student, PolicyConfig(flow_steps=2, pose_smoothing=lam))
        chunk = policy.predict_action_chunk(obs_at(env_obs))
        rec = policy.records[0]
        raw = cand[0, rec.chosen].numpy()
        np.testing.assert_allclose(rec.actions[rec.chosen], raw, atol=1e-7)
        np.testing.assert_allclose(chunk, smooth_pose_rows(raw, lam), atol=1e-6)
        np.testing.assert_allclose(rec.chunk, chunk, atol=1e-7)
        np.testing.assert_allclose(chunk[:, 6], raw[:, 6], atol=1e-7)
        if lam:
            assert np.abs(chunk[:, :3]).mean() < 0.5 * np.abs(raw[:, :3]).mean()
