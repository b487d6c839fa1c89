import math

import pytest
import torch

from hapticwam.train.schedule import WarmupCosine, make_scheduler, warmup_cosine


def test_exact_values():
    # warm-up 4, total 12: (k + 1) / 4 for k < 4, then 0.5 (1 + cos(pi (k - 4) / 8))
    got = [warmup_cosine(k, 4, 12) for k in range(13)]
    want = [0.25, 0.5, 0.75, 1.0] + [0.5 * (1 + math.cos(math.pi * (k - 4) / 8)) for k in range(4, 13)]
    assert got == pytest.approx(want, abs=1e-12)
    assert got[4] == 1.0 and got[8] == pytest.approx(0.5) and got[12] == pytest.approx(0.0, abs=1e-15)
    assert warmup_cosine(50, 4, 12) == pytest.approx(0.0, abs=1e-15)   # clamped past the end


def test_min_ratio_and_no_warmup():
    assert warmup_cosine(0, 0, 10) == 1.0
    assert warmup_cosine(5, 0, 10, min_ratio=0.1) == pytest.approx(0.1 + 0.9 * 0.5)
    assert warmup_cosine(10, 0, 10, min_ratio=0.1) == pytest.approx(0.1)
    assert warmup_cosine(3, 10, 10) == pytest.approx(0.4)     # all warm-up


def test_lambda_lr_per_group_and_state_round_trip():
    p1, p2 = torch.nn.Parameter(torch.zeros(1)), torch.nn.Parameter(torch.zeros(1))
    opt = torch.optim.AdamW([{"params": [p1], "lr": 1e-4}, {"params": [p2], "lr": 3e-4}])
    sched = make_scheduler(opt, warmup=2, total=6)
    lrs = []
    for _ in range(6):
        lrs.append([g["lr"] for g in opt.param_groups])      # the LR this update uses
        opt.step()
        sched.step()
    f = [warmup_cosine(k, 2, 6) for k in range(6)]
    assert [a for a, _ in lrs] == pytest.approx([1e-4 * x for x in f])
    assert [b for _, b in lrs] == pytest.approx([3e-4 * x for x in f])
    state = sched.state_dict()
    assert state["lr_lambdas"][0] == {"warmup": 2, "total": 6, "min_ratio": 0.0}


@pytest.mark.parametrize("args", [(-1, 10), (11, 10), (0, 0)])
def test_bad_arguments(args):
    with pytest.raises(ValueError, match="schedule"):
        WarmupCosine(*args)
