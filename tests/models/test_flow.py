import pytest
import torch

from hapticwam.models.flow import RectifiedFlow


@pytest.mark.parametrize("n_steps", [1, 3, 10, 37])
def test_constant_velocity_integrates_to_noise_minus_c(n_steps):
    g = torch.Generator().manual_seed(0)
    noise = torch.randn(3, 5, 4, generator=g, dtype=torch.float64)
    c = torch.randn(3, 5, 4, generator=g, dtype=torch.float64)
    calls = []

    def v(x, tau):
        calls.append(tau.clone())
        return c

    out = RectifiedFlow().sample(v, noise, n_steps)
    torch.testing.assert_close(out, noise - c, rtol=0, atol=1e-12)
    assert len(calls) == n_steps
    assert calls[0].shape == (3,) and float(calls[0][0]) == 1.0


def test_linear_path_is_integrated_exactly_by_its_own_velocity():
    # with v = eps - x0 (the true rectified-flow velocity), Euler from noise lands on x0
    g = torch.Generator().manual_seed(1)
    x0, eps = torch.randn(2, 7, generator=g), torch.randn(2, 7, generator=g)
    out = RectifiedFlow().sample(lambda x, tau: eps - x0, eps, 4)
    torch.testing.assert_close(out, x0, rtol=0, atol=1e-6)


def test_hidden_hook_sees_every_step_and_leaves_the_integral_unchanged():
    g = torch.Generator().manual_seed(4)
    x0, eps = torch.randn(2, 7, generator=g), torch.randn(2, 7, generator=g)
    seen = []
    out = RectifiedFlow().sample(lambda x, tau: (eps - x0, float(tau[0])), eps, 4,
                                 on_hidden=lambda i, h: seen.append((i, h)))
    assert torch.equal(out, RectifiedFlow().sample(lambda x, tau: eps - x0, eps, 4))
    assert seen == [(0, 1.0), (1, 0.75), (2, 0.5), (3, 0.25)]


def test_add_noise_x0_estimate_round_trip_per_frame_tau():
    g = torch.Generator().manual_seed(2)
    x0 = torch.randn(4, 6, 16, 8, 8, generator=g)
    eps = torch.randn_like(x0)
    fl = RectifiedFlow()
    for tau in (torch.rand(4, generator=g), torch.rand(4, 6, generator=g), 0.3):
        x_t = fl.add_noise(x0, eps, tau)
        torch.testing.assert_close(fl.x0_estimate(x_t, tau, fl.target(x0, eps)), x0, rtol=0, atol=1e-5)
    tau = torch.zeros(4, 6)
    tau[:, 2:] = 1.0
    x_t = fl.add_noise(x0, eps, tau)
    assert torch.equal(x_t[:, :2], x0[:, :2]) and torch.equal(x_t[:, 2:], eps[:, 2:])


def test_timesteps_and_step():
    ts = RectifiedFlow.timesteps(4)
    assert ts.tolist() == [1.0, 0.75, 0.5, 0.25, 0.0]
    x, v = torch.ones(2, 3), torch.full((2, 3), 2.0)
    torch.testing.assert_close(RectifiedFlow.step(x, v, torch.tensor([1.0, 1.0]), torch.tensor([0.75, 0.5])),
                               torch.tensor([[0.5] * 3, [0.0] * 3]))
    with pytest.raises(ValueError):
        RectifiedFlow.timesteps(0)


@pytest.mark.parametrize("dist", ["uniform", "logit_normal"])
def test_sample_tau_range_and_determinism(dist):
    fl = RectifiedFlow(tau_dist=dist)
    a = fl.sample_tau(20000, generator=torch.Generator().manual_seed(3))
    b = fl.sample_tau(20000, generator=torch.Generator().manual_seed(3))
    assert torch.equal(a, b) and a.shape == (20000,)
    assert float(a.min()) >= 0.0 and float(a.max()) <= 1.0
    assert abs(float(a.mean()) - 0.5) < 0.01
    # logit-normal concentrates mass in the middle: its variance is below uniform's 1/12
    if dist == "uniform":
        assert abs(float(a.var()) - 1 / 12) < 0.003
    else:
        assert float(a.var()) < 0.05


def test_bad_config_and_shapes_raise():
    with pytest.raises(ValueError, match="tau_dist"):
        RectifiedFlow(tau_dist="cosine")
    with pytest.raises(ValueError, match="prefix"):
        RectifiedFlow.add_noise(torch.zeros(2, 3), torch.zeros(2, 3), torch.zeros(3))
