import pytest
import torch
from torch import nn

from hapticwam.train.ema import EMA, ema_decay_at


class Net(nn.Module):
    def __init__(self):
        super().__init__()
        self.a = nn.Linear(2, 2)
        self.frozen = nn.Linear(2, 2)
        self.frozen.requires_grad_(False)
        self.register_buffer("stat", torch.zeros(2))
        self.register_buffer("count", torch.zeros((), dtype=torch.long))


def test_update_is_exact_exponential_average():
    torch.manual_seed(0)
    net = Net()
    ema = EMA(net, decay=0.9, warmup=False)
    w0 = net.a.weight.detach().clone()
    expected = w0.clone()
    for k in range(5):
        with torch.no_grad():
            net.a.weight.add_(1.0)
            net.stat.fill_(float(k + 1))
            net.count.fill_(k + 1)
        assert ema.update(net) == 0.9
        expected = 0.9 * expected + 0.1 * net.a.weight.detach()
    assert torch.allclose(ema.module.a.weight, expected, atol=1e-6)
    stat = torch.zeros(2)
    for k in range(5):
        stat = 0.9 * stat + 0.1 * (k + 1)
    assert torch.allclose(ema.module.stat, stat)                 # float buffers are averaged
    assert int(ema.module.count) == 5                            # integer buffers are copied
    assert torch.equal(ema.module.frozen.weight, net.frozen.weight)
    assert not any(p.requires_grad for p in ema.module.parameters())
    assert not ema.module.training


def test_warmup_decay():
    assert ema_decay_at(0.999, 0, True) == pytest.approx(0.1)
    assert ema_decay_at(0.999, 90, True) == pytest.approx(91 / 100)
    assert ema_decay_at(0.999, 100000, True) == 0.999
    assert ema_decay_at(0.999, 0, False) == 0.999


def test_copy_to_and_state_round_trip():
    torch.manual_seed(1)
    net = Net()
    ema = EMA(net, decay=0.5)
    with torch.no_grad():
        net.a.weight.mul_(3.0)
    ema.update(net)
    ema.update(net)
    state = ema.state_dict()
    assert set(state["shadow"]) == {"a.weight", "a.bias", "stat"}
    other = EMA(Net(), decay=0.5)
    other.load_state_dict(state)
    assert other.num_updates == 2
    assert torch.equal(other.module.a.weight, ema.module.a.weight)
    target = Net()
    ema.copy_to(target)
    assert torch.equal(target.a.weight, ema.module.a.weight)
    assert torch.equal(target.frozen.weight, net.frozen.weight)


def test_mismatched_state_is_refused():
    ema = EMA(Net())
    with pytest.raises(ValueError, match="does not match"):
        ema.load_state_dict({"decay": 0.9, "warmup": True, "num_updates": 0, "shadow": {"x": torch.zeros(1)}})
