"""Diffusion Policy baseline: config checks, shapes, the DDPM/DDIM schedule, deterministic sampling,
min-max normalisation round trips, overfitting a tiny batch of windows, the select_action queue
and history, checkpoints (kind check) and the latency helper."""
import dataclasses
import json

import numpy as np
import pytest
import torch

from hapticwam.bench.dp import dp_chunk_ms, example_obs
from hapticwam.data.episode import Episode
from hapticwam.data.synthetic import synthetic_episode
from hapticwam.data.windows import WindowSampler, collate
from hapticwam.models.diffusion_policy import (DDPMSchedule, DiffusionPolicy, DPConfig, DPNormalizer, dp_config,
                                               dp_config_from_dict, load_dp)
from hapticwam.checkpoint import CheckpointError, load_checkpoint, save_checkpoint



@pytest.fixture(scope="module")
def window_batch():
    """8 windows (2 per episode) cut from 4 synthetic episodes, collated to tensors."""
    eps = []
    for i, task in enumerate(("waffles", "carton", "egg", "waffles")):
        e = Episode(*synthetic_episode(task, i, tactile_grid=(12, 9)), None)
        e.meta["name"] = f"dp-{i}"
        eps.append(e)
    s = WindowSampler(eps, seed=0)
    b = collate([s[j] for j in range(0, len(s), 4)])
    return {k: torch.from_numpy(v) if isinstance(v, np.ndarray) and v.dtype.kind in "biuf" else v
            for k, v in b.items()}


def _normalizer(b) -> DPNormalizer:
    return DPNormalizer.fit(b["actions"].numpy(), b["robot_state"].numpy(), b["wrench_hist"].numpy())


def _policy(b=None, seed=0, **kw) -> DiffusionPolicy:
    torch.manual_seed(seed)
    return DiffusionPolicy(dp_config("tiny", **kw), _normalizer(b) if b is not None else None)


def _obs(batch=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    return {"obs_rgb": torch.randint(0, 256, (batch, 2, 64, 64, 3), generator=g, dtype=torch.uint8),
            "obs_state": torch.randn(batch, 2, 16, generator=g), "wrench_hist": torch.randn(batch, 32, 6, generator=g),
            "task_id": torch.arange(batch) % 3}


# --- config -------------------------------------------------------------------------------
@pytest.mark.parametrize("kw, match", [
    ({"n_action_steps": 17}, "n_action_steps"),
    ({"horizon": 18}, "divisible"),
    ({"num_inference_steps": 101}, "num_inference_steps"),
    ({"beta_schedule": "cosine"}, "beta_schedule"),
    ({"obs_horizon": 0}, "obs_horizon"),
    ({"down_dims": (30, 64)}, "n_groups"),
    ({"pool": "max"}, "pool"),
    ({"history_spacing_s": -0.1}, "history_spacing_s"),
])
def test_config_rejects_bad_values(kw, match):
    with pytest.raises(ValueError, match=match):
        DPConfig(**kw)


def test_size_registry_and_dict_round_trip():
    with pytest.raises(ValueError, match="unknown Diffusion Policy size"):
        dp_config("huge")
    cfg = dp_config("paper", num_inference_steps=16)
    assert dp_config_from_dict(json.loads(json.dumps(dataclasses.asdict(cfg)))) == cfg
    assert cfg.down_dims == (512, 1024, 2048) and cfg.obs_horizon == 2 and cfg.n_action_steps == 8


# --- shapes -------------------------------------------------------------------------------
def test_shapes_and_param_count():
    p = _policy()
    loss, m = p({**_obs(3), "actions": torch.randn(3, 16, 7)})
    assert loss.shape == () and torch.isfinite(loss) and set(m) == {"l_eps", "action_weight"}
    assert p.encode_obs(_obs(3)).shape == (3, p.cfg.cond_dim)
    chunk = p.eval().predict_action_chunk(_obs(3), generator=torch.Generator().manual_seed(0))
    assert chunk.shape == (3, 16, 7) and chunk.dtype == torch.float32
    trainable, total = p.report_params()
    assert trainable == total and 5e5 < total < 3e6                     # tiny: ~1.3 M


def test_window_batch_uses_frame_zero_repeated(window_batch):
    """Without obs_* keys the current frame and state are the whole (padded) history."""
    p = _policy(window_batch).eval()
    b = window_batch
    explicit = {"obs_rgb": b["rgb"][:, :1].repeat(1, 2, 1, 1, 1), "obs_state": b["robot_state"][:, None].repeat(1, 2, 1),
                "wrench_hist": b["wrench_hist"], "task_id": b["task_id"]}
    torch.testing.assert_close(p.encode_obs(b), p.encode_obs(explicit), rtol=0, atol=0)
    with pytest.raises(ValueError, match="images must be"):
        p.encode_obs({**explicit, "obs_rgb": explicit["obs_rgb"][:, :, :32]})


def test_action_weight_masks_the_loss():
    """With weights (1, 0) the loss ignores the second sample entirely."""
    p = _policy()
    b = {**_obs(2), "actions": torch.randn(2, 16, 7)}
    other = {**b, "actions": torch.cat([b["actions"][:1], 5 * torch.randn(1, 16, 7)])}
    w = torch.tensor([1.0, 0.0])
    g = lambda: torch.Generator().manual_seed(3)                     # noqa: E731
    with torch.no_grad():
        l_a, m = p({**b, "action_weight": w}, generator=g())
        l_b, _ = p({**other, "action_weight": w}, generator=g())
        l_both, _ = p(b, generator=g())
        l_other, _ = p(other, generator=g())
    torch.testing.assert_close(l_a, l_b, rtol=1e-6, atol=0)
    assert not torch.isclose(l_both, l_other) and float(m["action_weight"]) == 0.5


# --- schedule -------------------------------------------------------------------------------
def test_squaredcos_schedule_and_ddim_timesteps():
    s = DDPMSchedule(DPConfig())
    assert s.betas.shape == (100,) and float(s.betas.min()) > 0 and float(s.betas.max()) <= 0.999 + 1e-6
    ab = s.alphas_cumprod
    assert bool((ab[1:] < ab[:-1]).all()) and float(ab[0]) > 0.999 and float(ab[-1]) < 1e-3
    assert s.ddim_timesteps(10) == [90, 80, 70, 60, 50, 40, 30, 20, 10, 0]
    assert s.ddim_timesteps(100)[:3] == [99, 98, 97]
    with pytest.raises(ValueError):
        s.ddim_timesteps(0)


def test_ddim_with_the_true_noise_recovers_x0():
    """An oracle epsilon makes every DDIM step exact: x_t -> x_prev on the same (x0, eps) line."""
    s = DDPMSchedule(DPConfig())
    g = torch.Generator().manual_seed(0)
    x0 = torch.rand(4, 16, 7, generator=g) * 1.8 - 0.9
    eps = torch.randn(4, 16, 7, generator=g)
    x = s.add_noise(x0, eps, torch.full((4,), 90))
    steps = s.ddim_timesteps(10)
    for i, t in enumerate(steps):
        prev = steps[i + 1] if i + 1 < len(steps) else -1
        x = s.ddim_step(eps, t, prev, x)
        if prev >= 0:
            torch.testing.assert_close(x, s.add_noise(x0, eps, torch.full((4,), prev)), atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(x, x0, atol=1e-5, rtol=1e-5)


def test_ddim_same_seed_is_deterministic():
    p = _policy().eval()
    o = _obs(2)
    a = p.predict_action_chunk(o, generator=torch.Generator().manual_seed(7))
    b = p.predict_action_chunk(o, generator=torch.Generator().manual_seed(7))
    c = p.predict_action_chunk(o, generator=torch.Generator().manual_seed(8))
    assert torch.equal(a, b) and not torch.equal(a, c)
    noise = torch.randn(2, 16, 7, generator=torch.Generator().manual_seed(7))
    assert torch.equal(p.predict_action_chunk(o, noise=noise), a)


# --- normalisation ---------------------------------------------------------------------------
def test_normalizer_round_trip_and_constant_dims():
    g = np.random.default_rng(0)
    acts = g.normal(size=(50, 16, 7)) * [0.01, 0.01, 0.01, 0.05, 0.05, 0.05, 0.0] + [0, 0, 0, 0, 0, 0, 0.04]
    states, wr = g.normal(size=(50, 2, 16)), g.normal(size=(50, 32, 6)) * 5
    n = DPNormalizer.fit(acts, states, wr)
    x = torch.tensor(acts, dtype=torch.float32)
    y = n.normalize("action", x)
    assert float(y.min()) >= -1 - 1e-5 and float(y.max()) <= 1 + 1e-5
    torch.testing.assert_close(y.amin((0, 1))[:6], -torch.ones(6), atol=1e-5, rtol=0)
    torch.testing.assert_close(y.amax((0, 1))[:6], torch.ones(6), atol=1e-5, rtol=0)
    assert torch.allclose(y[..., 6], torch.zeros(()), atol=1e-6)          # constant gripper: centred
    torch.testing.assert_close(n.unnormalize("action", y), x, atol=1e-6, rtol=1e-5)
    w = torch.tensor(wr, dtype=torch.float32)
    torch.testing.assert_close(n.unnormalize("wrench", n.normalize("wrench", w)), w, atol=1e-5, rtol=1e-5)
    m = DPNormalizer.from_dict(n.to_dict())
    for k, v in n.state_dict().items():
        assert torch.equal(v, m.state_dict()[k]), k
    with pytest.raises(ValueError, match="max >= min"):
        DPNormalizer({**n.to_dict(), "wrench": {"min": [1.0] * 6, "max": [0.0] * 6}})


def test_chunks_come_back_in_physical_units(window_batch):
    """Sampling ends in [-1, 1] (clip) and is unnormalised into the fitted action range."""
    p = _policy(window_batch).eval()
    chunk = p.predict_action_chunk(window_batch, generator=torch.Generator().manual_seed(0))
    lo, hi = p.normalizer.action_min, p.normalizer.action_max
    assert bool((chunk >= lo - 1e-5).all()) and bool((chunk <= hi + 1e-5).all())


# --- learning -------------------------------------------------------------------------------
def test_loss_decreases_when_overfitting_windows(window_batch):
    """8 real windows with one fixed (noise, timestep, shift) draw: the denoiser must memorise them."""
    p = _policy(window_batch).train()
    opt = torch.optim.AdamW(p.parameters(), lr=1e-3)
    losses = []
    for _ in range(30):
        loss, _ = p(window_batch, generator=torch.Generator().manual_seed(123))
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[0] > 0.5 and losses[-1] < 0.25 * losses[0], losses


# --- select_action ----------------------------------------------------------------------------
def _env_obs(k: int, t=True) -> dict:
    g = np.random.default_rng(k)
    o = {"rgb": np.full((64, 64, 3), k, np.uint8), "robot_state": g.normal(size=16).astype(np.float32),
         "wrench_hist": g.normal(size=(32, 6)).astype(np.float32), "prev_action": np.zeros(7, np.float32),
         "task": "carton"}
    if t:
        o["t"] = 0.1 * k
    return o


def test_select_action_replans_every_n_action_steps():
    p = _policy(seed=1).eval()
    p.reset(seed=5)
    replans, acts = [], []
    for k in range(20):
        acts.append(p.select_action(_env_obs(k)))
        replans.append(p.n_replans)
    assert replans == [1] * 8 + [2] * 8 + [3] * 4
    assert all(a.shape == (7,) and a.dtype == np.float32 for a in acts)
    # the first 8 actions are the first 8 rows of the chunk sampled from the padded history
    first = {"obs_rgb": torch.from_numpy(np.stack([_env_obs(0)["rgb"]] * 2))[None],
             "obs_state": torch.from_numpy(np.stack([_env_obs(0)["robot_state"]] * 2))[None],
             "wrench_hist": torch.from_numpy(_env_obs(0)["wrench_hist"])[None], "task_id": torch.tensor([1])}
    chunk = p.predict_action_chunk(first, generator=torch.Generator().manual_seed(5))[0].numpy()
    np.testing.assert_allclose(np.stack(acts[:8]), chunk[:8], rtol=1e-6, atol=1e-7)
    # reset clears the queue and the history; the same seed reproduces the same actions
    p.reset(seed=5)
    again = [p.select_action(_env_obs(k)) for k in range(8)]
    np.testing.assert_array_equal(np.stack(again), np.stack(acts[:8]))
    assert p.n_replans == 1


@pytest.mark.parametrize("spacing, expect", [(None, 15), (0.3, 13), (0.486, 11)])
def test_select_action_history_spacing(spacing, expect):
    """At the replan of step 16 the earlier frame is the one nearest before t - spacing."""
    p = _policy(history_spacing_s=spacing).eval()
    p.reset(seed=0)
    seen = []
    orig = p.predict_action_chunk

    def spy(batch, **kw):
        seen.append(batch["obs_rgb"][0, :, 0, 0, 0].tolist())
        return orig(batch, **kw)

    p.predict_action_chunk = spy
    for k in range(17):
        p.select_action(_env_obs(k, t=k % 2 == 0))           # half the observations carry no "t": the clock
    assert seen[0] == [0, 0] and seen[2] == [expect, 16]


# --- checkpoints and latency -----------------------------------------------------------------
def test_checkpoint_round_trip_and_kind_check(tmp_path, window_batch):
    p = _policy(window_batch).eval()
    save_checkpoint(tmp_path / "dp", p, "dp", p.checkpoint_config(), p.normalizers())
    q = load_dp(tmp_path / "dp")
    o = _obs(2)
    assert torch.equal(q.predict_action_chunk(o, generator=torch.Generator().manual_seed(1)),
                       p.predict_action_chunk(o, generator=torch.Generator().manual_seed(1)))
    assert q.normalizers() == p.normalizers()
    with pytest.raises(CheckpointError, match=r"this is a 'dp' checkpoint, but a 'teacher' checkpoint was expected"):
        load_checkpoint(tmp_path / "dp", expected_kind="teacher")
    save_checkpoint(tmp_path / "teacher", p, "teacher", p.checkpoint_config(), p.normalizers())
    with pytest.raises(CheckpointError, match="'teacher' checkpoint, but a 'dp'"):
        load_dp(tmp_path / "teacher")


def test_dp_chunk_ms_measures_a_replan():
    p = _policy().eval()
    assert example_obs(p)["obs_rgb"].shape == (1, 2, 64, 64, 3)
    ms = dp_chunk_ms(p, n=3, warmup=1)
    assert isinstance(ms, float) and 0 < ms < 5000
    with pytest.raises(ValueError):
        dp_chunk_ms(p, n=0)
